"""Raw payloads from a zenoh key, handed to the loop without blocking zenoh's thread."""
from __future__ import annotations

import time

from .base import Inbox


class ZenohInput:
    capabilities: frozenset[str] = frozenset()

    def __init__(self, session, key: str, kind: str, name: str, inbox: Inbox):
        self.name = name
        self.kind = kind
        self.key = key
        self.inbox = inbox
        self.received = 0
        self.last_arrival: float | None = None
        # The callback only copies the bytes: never block or call zenoh from inside it.
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        self.last_arrival = time.monotonic()
        self.received += 1
        self.inbox.put((self.kind, sample.payload.to_bytes()))

    def pump(self) -> None:
        pass

    def stats(self) -> dict:
        age = None if self.last_arrival is None else round(time.monotonic() - self.last_arrival, 3)
        return {"key": self.key, "received": self.received, "age_s": age}

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # the session may already be closed
            pass
