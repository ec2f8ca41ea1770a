"""uvicorn's HTTP protocol with a time limit on request headers: uvicorn closes idle keep-alive
connections, but not one that has begun a request and sends its headers a byte at a time (or a
new connection that sends nothing). Such a connection is answered 408 and closed after
`header_timeout_s`; the body's own limit is the BodyTimeout middleware.

Every connection gets TCP_NODELAY: an answer goes out in two writes (headers, then body), and
without it the second waits for the client's delayed ACK of the first, ~40 ms on every request.
asyncio sets it only when the listening socket was made with IPPROTO_TCP by name, which a socket
bound by hand (`curiosity.service.serve.bind_rest`, uvicorn's own `--fd`/`--uds` paths) need not
be."""

import socket

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

TIMEOUT_RESPONSE = b"HTTP/1.1 408 Request Timeout\r\ncontent-length: 0\r\nconnection: close\r\n\r\n"


def timed_protocol(header_timeout_s: float) -> type:
    class HeaderTimedProtocol(HttpToolsProtocol):
        _header_timer = None

        def _arm(self) -> None:
            if self._header_timer is None:
                self._header_timer = self.loop.call_later(header_timeout_s, self._headers_too_slow)

        def _disarm(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _headers_too_slow(self) -> None:
            self._header_timer = None
            if not self.transport.is_closing():
                self.transport.write(TIMEOUT_RESPONSE)
                self.transport.close()

        def connection_made(self, transport) -> None:
            sock = transport.get_extra_info("socket")
            if sock is not None and sock.family in (socket.AF_INET, socket.AF_INET6):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            super().connection_made(transport)
            self._arm()  # a connection that never sends a request

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self._arm()

        def on_headers_complete(self) -> None:
            self._disarm()
            super().on_headers_complete()

        def connection_lost(self, exc) -> None:
            self._disarm()
            super().connection_lost(exc)

    return HeaderTimedProtocol
