"""The service's output side on zenoh: publishers, the state and map queryables, liveliness.

Queries arrive on zenoh's threads and are only queued; they are answered on the loop, from the
latest published payloads (or a fresh message before the first publication).
"""
from __future__ import annotations

from collections import deque
from typing import Callable

from . import protocol
from .protocol import Keys

PUBLISHED = ("state", "map", "diagnostics", "status")
QUERYABLE = ("state", "map")


class Outputs:
    def __init__(self, session, keys: Keys, fresh: Callable[[str], dict]):
        """``fresh(name)``: the message to answer a query with before anything was published."""
        self.keys = keys
        self._fresh = fresh
        self._latest: dict[str, bytes] = {}
        self._queries: deque = deque()
        self.pubs = {name: session.declare_publisher(getattr(keys, name)) for name in PUBLISHED}
        self.queryables = [session.declare_queryable(getattr(keys, name), self._queries.append, complete=True)
                           for name in QUERYABLE]
        self.token = session.liveliness().declare_token(keys.alive)  # dropping it undeclares it
        #: Called with (name, payload) after each publication (the recorder).
        self.tap: Callable[[str, bytes], None] | None = None

    def publish(self, name: str, msg: dict) -> None:
        payload = protocol.pack(msg)
        if name in QUERYABLE:
            self._latest[name] = payload
        self.pubs[name].put(payload)
        if self.tap is not None:
            self.tap(name, payload)

    def answer_queries(self) -> None:
        by_key = {getattr(self.keys, n): n for n in QUERYABLE}
        while self._queries:
            q = self._queries.popleft()
            name = by_key.get(str(q.key_expr))
            try:
                if name:
                    if name not in self._latest:
                        self._latest[name] = protocol.pack(self._fresh(name))
                    q.reply(getattr(self.keys, name), self._latest[name])
            finally:
                q.drop()

    def close(self) -> None:
        self.token.undeclare()
