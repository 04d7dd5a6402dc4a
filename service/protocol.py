"""uvicorn's h11 protocol with a header-read deadline: a client that has not finished sending a
request's headers within `header_timeout_s` of connecting (or of its previous response) is
disconnected, so slowloris connections cannot pile up. The body has its own budget (limits.py)."""

from __future__ import annotations

from uvicorn.protocols.http.h11_impl import H11Protocol


def with_header_timeout(header_timeout_s: float) -> type[H11Protocol]:
    """An H11Protocol subclass for `uvicorn.run(http=...)`."""

    class HeaderTimeoutH11(H11Protocol):
        _header_timer = None

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._arm()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self._arm()  # the next request on this connection gets its own deadline

        def connection_lost(self, exc) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
            super().connection_lost(exc)

        def _arm(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
            self._header_timer = self.loop.call_later(header_timeout_s, self._deadline)

        def _deadline(self) -> None:
            waiting = self.cycle is None or self.cycle.response_complete  # no request underway
            if waiting and not self.transport.is_closing():
                self.transport.close()

    return HeaderTimeoutH11
