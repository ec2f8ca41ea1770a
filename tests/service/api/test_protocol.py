"""The REST protocol: every accepted connection has TCP_NODELAY, whatever socket it came from.

Without it an answer written in two pieces (headers, then body) waits for the client's delayed
ACK, ~40 ms on every request, the plainest route included."""

import asyncio
import socket
import threading

import httpx
import uvicorn

from curiosity.service.api.protocol import timed_protocol
from curiosity.service.serve import bind_rest


async def plain_app(scope, receive, send):
    await send(
        {
            "type": "http.response.start",
            "status": 200,
            "headers": [(b"content-type", b"text/plain")],
        }
    )
    await send({"type": "http.response.body", "body": b"ok"})


def nodelay_of_accepted(listening: socket.socket) -> list[int]:
    """Serve two keep-alive requests on `listening`; TCP_NODELAY as each accepted socket had it."""
    seen: list[int] = []

    class Recording(timed_protocol(5.0)):
        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            seen.append(
                transport.get_extra_info("socket").getsockopt(
                    socket.IPPROTO_TCP, socket.TCP_NODELAY
                )
            )

    server = uvicorn.Server(
        uvicorn.Config(plain_app, lifespan="off", log_config=None, http=Recording)
    )
    thread = threading.Thread(
        target=lambda: asyncio.run(server.serve(sockets=[listening])), daemon=True
    )
    thread.start()
    try:
        while not server.started:
            threading.Event().wait(0.01)
        port = listening.getsockname()[1]
        with httpx.Client() as client:
            assert [client.get(f"http://127.0.0.1:{port}/").text for _ in range(2)] == ["ok", "ok"]
    finally:
        server.should_exit = True
        thread.join(10)
    return seen


def test_a_connection_on_the_bound_rest_socket_has_nodelay():
    assert nodelay_of_accepted(bind_rest("127.0.0.1", 0)) == [1]  # one keep-alive connection


def test_a_connection_on_a_socket_not_named_tcp_has_nodelay_too():
    # proto 0: asyncio leaves such a socket's connections without TCP_NODELAY
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    assert sock.proto == 0
    assert nodelay_of_accepted(sock) == [1]
