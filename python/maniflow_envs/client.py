"""A small synchronous client for the openpi policy-server protocol.

Protocol (as ``openpi_client.websocket_client_policy.WebsocketClientPolicy`` 0.1.2 speaks it):

* plain WebSocket ``ws://host:port`` (path ``/``), no subprotocol, no compression, no message
  size limit; optional header ``Authorization: Api-Key <key>``; keepalive ping every 20 s,
  connection dropped if no pong within 20 s; open timeout 10 s;
* the server first sends one binary frame: the metadata (a msgpack map);
* then strictly request/response: one binary msgpack map out, one binary msgpack map back;
* a TEXT frame from the server is an error message (the reference server then closes with
  code 1011): :class:`ServerError` is raised with that message.

Each connection has its own observation history on the ManiFlow server: open a new client to
start a fresh episode.
"""

from __future__ import annotations

from typing import Any

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from . import wire

__all__ = ["PolicyClient", "ServerError"]


class ServerError(RuntimeError):
    """The server reported an error (text frame) or broke the protocol / closed the connection."""


def make_uri(host: str, port: int | None) -> str:
    uri = host if host.startswith(("ws://", "wss://")) else f"ws://{host}"
    if port is not None:
        uri += f":{port}"
    return uri


class PolicyClient:
    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int | None = 8000,
        api_key: str | None = None,
        open_timeout: float = 10.0,
        ping_interval: float | None = 20.0,
        ping_timeout: float | None = 20.0,
    ) -> None:
        self.uri = make_uri(host, port)
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        kwargs = dict(
            compression=None,
            max_size=None,
            additional_headers=headers,
            open_timeout=open_timeout,
            ping_interval=ping_interval,
            ping_timeout=ping_timeout,
        )
        try:
            try:
                # websockets >= 17.1 deprecates using connect() without `with` unless legacy=True
                self._ws = connect(self.uri, legacy=True, **kwargs)
            except TypeError:
                self._ws = connect(self.uri, **kwargs)
        except (OSError, TimeoutError) as e:
            raise ConnectionError(f"cannot connect to policy server at {self.uri}: {e}") from e
        except Exception as e:  # websockets.InvalidHandshake, InvalidURI, ...
            raise ConnectionError(f"WebSocket handshake with {self.uri} failed: {e}") from e
        try:
            first = self._recv()
            if not isinstance(first, dict):
                raise ServerError(
                    f"server metadata must be a msgpack map, got {type(first).__name__}"
                )
        except BaseException:
            self.close()
            raise
        self.metadata: dict = first

    def _recv(self) -> Any:
        try:
            msg = self._ws.recv()
        except ConnectionClosed as e:
            raise ServerError(f"connection closed by the server ({e})") from e
        if isinstance(msg, str):
            raise ServerError(f"Error in inference server:\n{msg}")
        try:
            return wire.unpack(msg)
        except Exception as e:
            raise ServerError(f"undecodable frame from the server: {e}") from e

    def infer(self, obs: dict) -> dict:
        """Send one observation map, return the server's result map."""
        data = wire.pack(obs)
        try:
            self._ws.send(data)
        except ConnectionClosed as e:
            raise ServerError(f"connection closed by the server ({e})") from e
        result = self._recv()
        if not isinstance(result, dict):
            raise ServerError(f"server result must be a msgpack map, got {type(result).__name__}")
        return result

    def close(self) -> None:
        try:
            self._ws.close()
        except Exception:
            pass

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
