"""A defended policy server (``bera serve``) and its client.

    bera serve --policy models/default/policy --defense bera --defense-dir models/default/defense --port 8765

:mod:`bera.serve.app` (the FastAPI app: ``POST /act``, ``GET /health``, ``GET /metrics``),
:mod:`bera.serve.batching` (concurrent requests in one forward pass), :mod:`bera.serve.metrics`
(Prometheus text), :mod:`bera.serve.client` (:class:`Client`), :mod:`bera.serve.server`
(:class:`ServeConfig`, uvicorn), :mod:`bera.serve.rollout` (the simulated arm driven through a
server). The server stack is the ``serve`` extra: ``pip install "bera[serve]"``.
"""

from bera.serve.client import Client, ServerRefused

__all__ = ["Client", "ServerRefused", "ServeConfig", "create_app", "serve"]


def __getattr__(name):  # the server stack loads only when asked for
    if name in ("ServeConfig", "serve", "load_predictor"):
        from bera.serve import server

        return getattr(server, name)
    if name == "create_app":
        from bera.serve.app import create_app

        return create_app
    raise AttributeError(f"module 'bera.serve' has no attribute {name!r}")
