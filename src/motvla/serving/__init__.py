"""Serving a trained policy: ``motvla serve`` (openpi's websocket policy protocol) and the client that plays it.

May import: core and the policy spec (:mod:`motvla.inference.spec`: the server is handed a policy; it builds none). Must never import:
Lightning, train, sim, experiments, cli.

Needs the ``serve`` extra (websockets, msgpack): ``pip install -e '.[serve]'`` (scripts/setup.sh installs it)."""

from motvla.core.errors import MissingExtraError

try:
    import msgpack  # noqa: F401
    import websockets  # noqa: F401
except ImportError as e:  # named with the fix where a command first needs it
    raise MissingExtraError(f"motvla.serving needs the serve extra: pip install -e '.[serve]' ({e})") from e

from motvla.serving.client import RemotePolicy, ServerError
from motvla.serving.server import PolicyServer, ServerThread

__all__ = ["PolicyServer", "RemotePolicy", "ServerError", "ServerThread"]
