"""The lab's workspace: the 13 m × 19 m area the UWB receivers cover, centred on the origin of
the global frame (thesis §2.2), x across 13 m and y across 19 m.

One place for its size, read by the controller (path checks, geofence), the simulator (the
tracked area an experiment must stay in) and the figures. Constants only: no logic, no I/O.
"""

WORKSPACE_HALF_X_M = 6.5
WORKSPACE_HALF_Y_M = 9.5
