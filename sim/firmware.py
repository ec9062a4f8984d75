"""The force plate's Arduino firmware (thesis appendix A.1), emulated sample by sample.

The plate's analog output goes through a 10-bit ADC (counts 0..1023, stored as counts/10). The
firmware keeps a 251-slot array; every 251 samples `calAverage()` folds the first 250 of them
into a running average, rejecting samples more than `rule` = 3 standard deviations from it;
every 500 ms (TimedAction) `outputAverage()` runs `calAverage()` once more on whatever the array
holds (part new, part left from the last block — the original's behaviour), converts with the
calibration curve F = 12.4·average − 182.48, prints it after the plate's tag (`!` robot 1,
`_` robot 2) and resets the average. The quirks are kept on purpose, because they shape what
the real plates report: the int accumulator in `calAverage` truncates, so the rejection window
is centred a little low; the output re-uses samples; a block ending right after an output
divides by k = 0 and rejects everything, printing −182.48 once.

The sensor in front of the ADC is modelled by per-sample Gaussian noise (N), an offset error (N,
the thesis's "calibration issues") and rare glitch samples. Timing: one `analogRead` + loop
≈ 120 µs, `calAverage()` blocks the loop for ≈ 30 ms (250 divisions and `pow` calls on an
ATmega328 — an estimate; both are parameters).

Pure: the caller gives the true force as arrays of (time, newtons) and a seeded numpy
Generator; nothing here reads a clock or does I/O. `line_text` is left to the force service's
protocol encoder; this module returns the numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

CAL_SLOPE_N = 12.4  # N per (counts/10): F = 12.4·avg − 182.48 (appendix A.1)
CAL_OFFSET_N = 182.48
BLOCK = 250  # samples per average (the array has one slot more, never used in the sums)


def counts_for_force(force_n: np.ndarray | float) -> np.ndarray | float:
    """ADC counts (before rounding) the calibration curve maps to ``force_n``."""
    return (np.asarray(force_n) + CAL_OFFSET_N) / (CAL_SLOPE_N / 10.0)


def force_for_average(average: float) -> float:
    """The firmware's calibration: its average is counts/10."""
    return average * CAL_SLOPE_N - CAL_OFFSET_N


@dataclass(frozen=True)
class FirmwareParams:
    sample_s: float = 120e-6  # analogRead (~112 µs) + loop overhead
    calaverage_s: float = 0.030  # time the loop is blocked in calAverage()
    output_ms: int = 500  # TimedAction interval
    rule: float = 3.0  # reject beyond rule·σ
    noise_n: float = 2.0  # sensor + ADC noise per sample, N (σ)
    offset_n: float = 0.0  # calibration offset error, N (added to every reading)
    glitch_prob: float = 2e-4  # a sample reads 0 or 1023 (loose connector, EMI)


@dataclass(frozen=True)
class FirmwareOutput:
    t_s: float  # when the line left the Arduino (start of Serial.println)
    force_n: float  # the value printed


class PlateFirmware:
    """One plate's Arduino, running from ``start_s`` (its own boot time)."""

    def __init__(self, params: FirmwareParams, rng: np.random.Generator, start_s: float = 0.0) -> None:
        self.p = params
        self.rng = rng  # the sensor noise
        # the glitches from a stream of their own, one uniform per sample: each stream then
        # gives the same numbers whether a span's samples are drawn at once or in pieces
        self.glitch_rng = np.random.default_rng(int(rng.integers(0, 2**63)))
        self.mem = np.zeros(BLOCK + 1)
        self.n = -1
        self.k = 0
        self.m = 0
        self.tot_average = 0.0
        self.tot_var = 0.0
        self.t = start_s  # the firmware's clock: time of the next loop iteration
        self.previous_ms = math.floor(start_s * 1000.0)  # TimedAction starts at construction

    # --- the sensor in front of the ADC --------------------------------------------------------

    def _read(self, times: np.ndarray, hist_t: np.ndarray, hist_f: np.ndarray) -> np.ndarray:
        """analogRead()/10.0 at ``times``, with the true force held from ``hist``."""
        idx = np.clip(np.searchsorted(hist_t, times, side="right") - 1, 0, len(hist_f) - 1)
        force = hist_f[idx] + self.p.offset_n + self.rng.normal(0.0, self.p.noise_n, times.size)
        counts = np.clip(np.rint(counts_for_force(force)), 0, 1023)
        if self.p.glitch_prob > 0:
            u = self.glitch_rng.random(times.size)
            glitch = u < self.p.glitch_prob
            if glitch.any():  # half of them read 0 counts, half full scale
                counts[glitch] = np.where(u[glitch] < self.p.glitch_prob / 2.0, 0.0, 1023.0)
        return counts / 10.0

    # --- the firmware ----------------------------------------------------------------------------

    def _cal_average(self) -> None:
        mem = self.mem[:BLOCK]
        total = float(np.floor(mem).sum())  # `int sum; sum = sum + mem[i]` truncates each step
        m = self.m
        average = (self.tot_average * m + total) / (m + BLOCK)
        d = mem - average
        var = float(d @ d) / BLOCK
        k = self.k
        if k == 0:  # float division by zero on the AVR: inf·0 → NaN, every sample rejected
            self.tot_var = math.nan
        else:
            self.tot_var = self.tot_var * ((k - 250.0) / k) + BLOCK * var / k
        dev = math.sqrt(self.tot_var) if self.tot_var >= 0 else math.nan
        if math.isnan(dev):
            return
        ok = (mem >= average - self.p.rule * dev) & (mem <= average + self.p.rule * dev)
        n_ok = int(np.count_nonzero(ok))
        if n_ok:
            kept = float(mem.sum()) if n_ok == BLOCK else float(mem[ok].sum())  # usually all of them
            self.tot_average = (self.tot_average * m + kept) / (m + n_ok)
            self.m = m + n_ok

    def _output(self) -> float:
        self._cal_average()
        force = force_for_average(self.tot_average)
        self.k = 0
        self.m = 0
        self.tot_average = 0.0
        self.tot_var = 0.0
        return force

    def next_output_s(self) -> float:
        """The earliest time the next line can come out (TimedAction's due time; the line is
        later when the loop is busy then). Timing never depends on the force values, so a
        caller may run the firmware only from this time on."""
        return (self.previous_ms + self.p.output_ms) / 1000.0

    def run_until(self, t_end: float, hist_t: np.ndarray, hist_f: np.ndarray) -> list[FirmwareOutput]:
        """Run the loop up to ``t_end``; the true force is ``hist_f`` held from each ``hist_t``
        (ascending; it must cover the span since the last call).

        The loop's timing never depends on the values it reads, so this plans the span first
        (which samples go into which slots, where the block wraps, when a line is printed),
        reads every sample of the span in one go, then runs the averages in order."""
        p = self.p
        s = p.sample_s
        # 1. the plan: ("read", first slot, count, offset in the span's samples) / ("wrap",) /
        #    ("print", t); a read is the loop's iterations until the block wraps, TimedAction
        #    fires or the span ends, each reading at t_i and checking the timer at t_i + s
        plan: list[tuple] = []
        starts: list[float] = []
        counts: list[int] = []
        t, n, previous_ms, offset = self.t, self.n, self.previous_ms, 0
        while t < t_end:
            if n >= BLOCK:  # the next iteration wraps: n = 0, calAverage()
                n = -1
                plan.append(("wrap",))
                t += p.calaverage_s
                continue
            count = min(BLOCK - n, max(1, int(math.ceil((t_end - t) / s))))
            fire = _first_due(t, s, count, previous_ms + p.output_ms)
            if fire is not None:
                count = fire + 1
            plan.append(("read", n + 1, count, offset))
            starts.append(t)
            counts.append(count)
            offset += count
            n += count
            t = (t + s * (count - 1)) + s  # the last iteration's timer check
            if fire is not None:
                previous_ms = math.floor(t * 1000.0)
                plan.append(("print", t))
                t += p.calaverage_s  # outputAverage() runs calAverage() too
        self.t, self.n, self.previous_ms = t, n, previous_ms
        if not plan:
            return []
        # 2. every sample of the span at once: t_i = start + s·i within each read
        values = np.empty(0)
        if counts:
            within = np.arange(offset) - np.repeat(np.cumsum(counts) - counts, counts)
            values = self._read(np.repeat(starts, counts) + s * within, hist_t, hist_f)
        # 3. the firmware's averages, in order
        out: list[FirmwareOutput] = []
        mem = self.mem
        for step in plan:
            if step[0] == "read":
                _, first, count, off = step
                mem[first : first + count] = values[off : off + count]
                self.k += count
            elif step[0] == "wrap":
                self._cal_average()
            else:
                out.append(FirmwareOutput(step[1], self._output()))
        return out


def _first_due(t: float, s: float, count: int, due_ms: int) -> int | None:
    """The first of ``count`` iterations from ``t`` whose timer check (t + s·i + s) reaches
    ``due_ms``, or None: TimedAction fires when floor(check·1000) >= due."""
    def due(i: int) -> bool:
        return math.floor((t + s * i + s) * 1000.0) >= due_ms

    if not due(count - 1):
        return None
    # a first guess from the arithmetic, then the exact test on either side (rounding)
    i = min(max(int(math.ceil((due_ms / 1000.0 - t) / s)) - 1, 0), count - 1)
    while i > 0 and due(i - 1):
        i -= 1
    while not due(i):
        i += 1
    return i
