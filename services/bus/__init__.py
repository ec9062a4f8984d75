"""The bus layer every service uses: settings, the Node (session, typed pub/sub/queryables,
liveliness, status, shutdown) and a rate keeper. Nothing else belongs here."""

from services.bus.node import BusUnavailable, Node, Publisher, QueryError, Request, run_service
from services.bus.ratekeeper import Ratekeeper
from services.bus.settings import BusSettings, SettingsError, exit_on_bad_settings

__all__ = ["BusSettings", "BusUnavailable", "Node", "Publisher", "QueryError", "Ratekeeper", "Request", "SettingsError",
           "run_service", "exit_on_bad_settings"]
