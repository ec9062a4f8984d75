"""The quiet live run of tests/load (one per package: pytest keys a package fixture to the
conftest that holds it, so the run here is this directory's own)."""

from tests.load.conftest import quiet  # noqa: F401
