"""``bera.serve.Client``: a Python client of ``bera serve`` with the policy interface.

    >>> from bera.serve import Client
    >>> with Client("http://127.0.0.1:8765") as c:
    ...     reply = c.act(image, "grasp the fanta can")      # the server's JSON reply
    ...     action = c.select_action({"image": image, "instruction": "grasp the fanta can"})

``predict(images, instructions, joints=None)`` and ``last_info`` (``fallback``,
``fallback_reason``, ``erased``, ``batch_size`` per frame) mirror the in-process wrappers, so a
client stands wherever a policy does (``bera sim rollout --server URL``, the evaluation
protocol). Frames go as lossless PNG by default (the server sees the pixels the caller has);
``encoding="npy"`` sends the raw uint8 array instead.
"""

from __future__ import annotations

import numpy as np

from bera.serve.codec import encode_npy, encode_png

ENCODINGS = {"png": (encode_png, "frame.png", "image/png"), "npy": (encode_npy, "frame.npy", "application/octet-stream")}


class ServerRefused(ValueError):
    """The server answered 4xx: the request was bad (``status``, the server's ``message``)."""

    def __init__(self, status: int, message: str):
        super().__init__(f"server refused the request ({status}): {message}")
        self.status, self.message = status, message


class Client:
    """Calls a ``bera serve`` server.

    Args:
        url: the server, e.g. ``http://127.0.0.1:8765``.
        timeout: seconds per request.
        encoding: "png" (lossless, small) or "npy" (raw uint8, no compression).
        session: an ``httpx.Client`` to use instead of a new one (e.g. FastAPI's ``TestClient``);
            its own timeout applies.
    """

    def __init__(self, url: str = "http://127.0.0.1:8765", timeout: float = 30.0, encoding: str = "png", session=None):
        if encoding not in ENCODINGS:
            raise ValueError(f"encoding must be one of {sorted(ENCODINGS)}, got {encoding!r}")
        if not (isinstance(timeout, (int, float)) and timeout > 0):
            raise ValueError(f"timeout must be > 0 seconds, got {timeout!r}")
        self.encoding = encoding
        if session is None:
            import httpx

            if not isinstance(url, str) or not url.startswith(("http://", "https://")):
                raise ValueError(f"url must start with http:// or https://, got {url!r}")
            # trust_env=False: no proxy from the environment between a robot and its policy server
            session = httpx.Client(base_url=url.rstrip("/"), timeout=timeout, trust_env=False)
            self._owned = True
        else:
            self._owned = False
        self.url, self.timeout, self._http = url, timeout, session
        self.last_info: dict | None = None
        self.last_reply: dict | None = None

    # ---------------------------------------------------------------- calls
    def _send(self, method: str, path: str, **kwargs):
        """The HTTP call; a transport failure becomes ``ConnectionError`` / ``TimeoutError``."""
        import httpx

        try:
            return getattr(self._http, method)(path, **kwargs)
        except httpx.TimeoutException as err:
            raise TimeoutError(f"{self.url}{path}: no answer within {self.timeout} s ({err})") from None
        except httpx.TransportError as err:
            raise ConnectionError(f"{self.url}{path}: {type(err).__name__}: {err}") from None

    def _check(self, r) -> dict:
        try:
            doc = r.json()
        except ValueError:
            doc = {"error": r.text[:200]}
        if 400 <= r.status_code < 500:
            raise ServerRefused(r.status_code, doc.get("error", str(doc)) if isinstance(doc, dict) else str(doc))
        if r.status_code >= 500:
            raise RuntimeError(f"server error {r.status_code}: {doc}")
        return doc

    def health(self) -> dict:
        """``GET /health`` (the policy, the defense, image size, joints, batching)."""
        return self._check(self._send("get", "/health"))

    def metrics(self) -> str:
        """``GET /metrics``: the Prometheus text."""
        r = self._send("get", "/metrics")
        if r.status_code != 200:
            raise RuntimeError(f"GET /metrics answered {r.status_code}")
        return r.text

    def act(self, image: np.ndarray, instruction: str, joints=None) -> dict:
        """The server's reply for one frame: ``action``, ``fallback``, ``verdict``, ...

        Args:
            image: (H, W, 3) uint8.
            instruction: the task instruction.
            joints: (D,) the robot's current joints (the safe action if the defense fails).
        """
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3:
            raise ValueError(f"image must be (H, W, 3) uint8, got {image.dtype} {image.shape}")
        enc, fname, mime = ENCODINGS[self.encoding]
        data = {"instruction": instruction}
        if joints is not None:
            data["joints"] = "[" + ",".join(repr(float(v)) for v in np.ravel(joints)) + "]"
        r = self._send("post", "/act", files={"image": (fname, enc(image), mime)}, data=data)
        self.last_reply = self._check(r)
        return self.last_reply

    def select_action(self, observation: dict) -> np.ndarray:
        """(D,) float32 for an observation with ``image``, ``instruction`` and optional ``joints``."""
        reply = self.act(observation["image"], observation["instruction"], observation.get("joints"))
        self.last_info = _info([reply])
        return np.asarray(reply["action"], np.float32)

    def predict(self, images, instructions, joints=None) -> np.ndarray:
        """(N, D) float32, one request per frame (the server batches concurrent callers, not this
        loop); ``last_info`` holds each frame's ``fallback``, ``fallback_reason``, ``erased``."""
        images = np.asarray(images)
        if images.ndim != 4 or len(images) != len(instructions):
            raise ValueError(f"images (N, H, W, 3) and N instructions expected, got {images.shape} and {len(instructions)}")
        replies = [self.act(images[i], instructions[i], None if joints is None else joints[i]) for i in range(len(images))]
        self.last_info = _info(replies)
        return np.asarray([r["action"] for r in replies], np.float32)

    def reset(self) -> None:
        return None

    def close(self) -> None:
        if self._owned:
            self._http.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _info(replies: list[dict]) -> dict:
    v = [r.get("verdict") or {} for r in replies]
    return {"fallback": np.array([bool(r["fallback"]) for r in replies]),
            "fallback_reason": np.array([r.get("fallback_reason", "") for r in replies], dtype=str),
            "erased": np.array([bool(x.get("erased", False)) for x in v]),
            "batch_size": np.array([int(r.get("batch_size", 0)) for r in replies])}
