"""The typed bus: zenoh for services, memory for the harness, one interface."""

from esther_shared.bus.core import Bus, BusStats, Publisher, Subscription, Token, key_matches
from esther_shared.bus.memory import MemoryBus, MemoryNetwork
from esther_shared.bus.settings import BusSettings, RouterSettings

__all__ = [
    "Bus",
    "BusSettings",
    "BusStats",
    "MemoryBus",
    "MemoryNetwork",
    "Publisher",
    "RouterSettings",
    "Subscription",
    "Token",
    "key_matches",
]
