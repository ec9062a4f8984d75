"""The lab's zenoh router: the router built into the eclipse-zenoh package, configured from
services/router/router.json5, with the usual liveliness token and status queryable."""
