"""``bera serve``: a defended policy behind HTTP (FastAPI + uvicorn).

    POST /act      an image and an instruction -> the action and the defense's verdict
    GET  /health   200 while the server answers
    GET  /metrics  Prometheus text: requests, latency, batch sizes, erase and fallback rates

``POST /act`` takes multipart form data (``image``: a PNG / JPEG / ``.npy`` file;
``instruction``; optional ``joints``: the robot's current joints as a JSON list) or a JSON body
(``{"image": [[[r, g, b], ...], ...] or base64 of a PNG / JPEG / .npy file, "instruction": ...,
"joints": [...]}``). The reply::

    {"action": [...], "fallback": false, "fallback_reason": "", "defense": "bera",
     "verdict": {"erased": true, "erased_patches": [[row, col], ...], "frame_score": 0.9,
                 "scores": [...], "grid": [8, 8]},
     "batch_size": 4, "latency_ms": 31.2}

Bad requests get a 4xx and ``{"error": "..."}`` naming the bad value; nothing a caller sends
answers a 500. The policy runs behind the fail-closed wrappers of :mod:`bera.defense.fail_closed`
(``on_error="hold"``): a frame whose defense failed is answered with the safe action and
``"fallback": true`` (status 200). A frame that is not answered within ``request_timeout_s``
gets the same safe action, ``fallback_reason`` saying so.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import json
import math
import time
from contextlib import asynccontextmanager

import numpy as np
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response

from bera.serve.batching import Batcher, BatchConfig, QueueFull
from bera.serve.codec import BadInput, decode_image_bytes, decode_image_json, decode_joints, jsonable
from bera.serve.metrics import Metrics

FIELDS = ("image", "instruction", "joints")
MAX_INSTRUCTION = 1000


def parse_fields(fields: dict) -> tuple[np.ndarray, str, np.ndarray | None]:
    """(image (H, W, 3) uint8, instruction, joints (D,) or None) from a request's fields.

    Args:
        fields: field name -> value: bytes (an uploaded file), str (a form field or base64
            text) or a JSON value.
    """
    unknown = sorted(set(fields) - set(FIELDS))
    if unknown:
        raise BadInput(f"unknown field(s) {unknown}; POST /act takes {list(FIELDS)}")
    if "image" not in fields:
        raise BadInput("missing field 'image' (a PNG / JPEG / .npy file, e.g. curl -F image=@frame.png)")
    if "instruction" not in fields:
        raise BadInput("missing field 'instruction' (e.g. -F \"instruction=grasp the fanta can\")")
    img = fields["image"]
    if isinstance(img, bytes):
        image = decode_image_bytes(img)
    elif isinstance(img, str):
        try:
            raw = base64.b64decode(img, validate=True)
        except (binascii.Error, ValueError):
            raise BadInput("image: a text value must be base64 of a PNG / JPEG / .npy file; in a form, upload the "
                           "file itself (curl -F image=@frame.png)") from None
        image = decode_image_bytes(raw)
    else:
        image = decode_image_json(img)
    instruction = fields["instruction"]
    if not isinstance(instruction, str):
        raise BadInput(f"instruction must be a string, got {type(instruction).__name__}")
    if not instruction.strip():
        raise BadInput("instruction is empty")
    if len(instruction) > MAX_INSTRUCTION:
        raise BadInput(f"instruction has {len(instruction)} characters; at most {MAX_INSTRUCTION}")
    joints = decode_joints(fields["joints"]) if fields.get("joints") not in (None, "") else None
    return image, instruction, joints


async def read_fields(request, max_bytes: int) -> dict:
    """The fields of a ``POST /act`` request, multipart form or JSON."""
    size = request.headers.get("content-length")
    if size is not None and size.isdigit() and int(size) > max_bytes:
        raise BadInput(f"request body of {int(size)} bytes; at most {max_bytes}", status=413)
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype in ("multipart/form-data", "application/x-www-form-urlencoded"):
        from starlette.formparsers import MultiPartException

        try:
            form = await request.form(max_files=4, max_fields=16, max_part_size=max_bytes)
        except MultiPartException as err:
            raise BadInput(f"malformed form data: {err.message}", status=400) from None
        fields = {}
        for key, value in form.multi_items():
            if key in fields:
                raise BadInput(f"field {key!r} given more than once")
            if isinstance(value, str):
                if key == "image":
                    raise BadInput("image must be a file upload (curl -F image=@frame.png), not a text field")
                fields[key] = value
            else:
                fields[key] = await value.read()
        return fields
    if ctype == "application/json":
        body = await request.body()
        if len(body) > max_bytes:
            raise BadInput(f"request body of {len(body)} bytes; at most {max_bytes}", status=413)
        try:
            doc = json.loads(body)
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise BadInput(f"the body is not valid JSON ({err})", status=400) from None
        if not isinstance(doc, dict):
            raise BadInput(f"the JSON body must be an object with {list(FIELDS)}, got {type(doc).__name__}")
        return doc
    raise BadInput(f"content type {ctype or 'none'!r} not accepted: send multipart/form-data (curl -F) or "
                   "application/json", status=415)


def verdict(info: dict, grid: tuple[int, int] | None) -> dict | None:
    """The defense's verdict on one frame, from its row of ``last_info`` (None: it reports none)."""
    if "erased" not in info and "I_backdoor" not in info:
        return None
    out: dict = {"erased": bool(info.get("erased", False))}
    mask = info.get("I_backdoor")
    if mask is not None:
        mask = np.asarray(mask, bool).reshape(-1)
        gw = grid[1] if grid else int(round(math.sqrt(mask.size)))
        out["erased_patches"] = [[int(i // gw), int(i % gw)] for i in np.flatnonzero(mask)]
        out["grid"] = list(grid) if grid else [mask.size // gw, gw]
    for k in ("frame_score", "scores"):
        if k in info:
            out[k] = np.round(np.asarray(info[k], np.float64), 5)
    return jsonable(out)


def create_app(predictor, batch: BatchConfig | None = None, meta: dict | None = None,
               request_timeout_s: float = 30.0, max_body_bytes: int = 8 << 20):
    """The FastAPI app serving `predictor`.

    Args:
        predictor: a fail-closed wrapper (:class:`bera.defense.fail_closed.FailClosedPolicy` or a
            subclass) with a safe action.
        batch: how requests are batched (:class:`BatchConfig`).
        meta: what ``/health`` reports (policy checkpoint, defense name).
        request_timeout_s: a frame not answered by then gets the safe action (``fallback``).
        max_body_bytes: the largest request body accepted (413 past it).
    """
    if getattr(predictor, "safe_action", None) is None:
        raise ValueError("the predictor has no safe action (its embodiment's home does not fit): give safe_action=")
    if not (isinstance(request_timeout_s, (int, float)) and math.isfinite(request_timeout_s) and request_timeout_s > 0):
        raise ValueError(f"request_timeout_s must be > 0, got {request_timeout_s!r}")
    meta = dict(meta or {})
    name = meta.setdefault("defense", getattr(predictor, "name", "none"))
    metrics = Metrics(name)
    batcher = Batcher(predictor, batch, on_batch=metrics.on_batch)
    tap = getattr(getattr(predictor, "defender", None), "tap", None)
    grid = tuple(tap.grid) if tap is not None else None

    @asynccontextmanager
    async def lifespan(app):
        batcher.start()
        yield
        await asyncio.to_thread(batcher.close)

    app = FastAPI(title="bera serve", summary="a policy behind a fail-closed test-time backdoor defense", lifespan=lifespan)
    app.state.batcher, app.state.metrics, app.state.predictor = batcher, metrics, predictor

    def error(status: int, message: str, t0: float):
        metrics.request("/act", status, time.perf_counter() - t0)
        return JSONResponse({"error": message}, status_code=status)

    def held(joints, reason: str) -> tuple[np.ndarray, dict]:
        return predictor.safe_actions(1, None if joints is None else joints[None])[0], {"fallback": True, "fallback_reason": reason}

    @app.post("/act")
    async def act(request: Request):
        t0 = time.perf_counter()
        try:
            image, instruction, joints = parse_fields(await read_fields(request, max_body_bytes))
            predictor._validate(image[None], [instruction], None if joints is None else joints[None])
        except BadInput as err:
            return error(err.status, str(err), t0)
        except (ValueError, TypeError) as err:  # the predictor's own checks: image size, instruction, joints
            return error(422, str(err), t0)
        except Exception as err:  # noqa: BLE001 - e.g. the client went away mid-upload
            return error(400, f"could not read the request: {type(err).__name__}: {err}", t0)
        batch_size = 0
        try:
            fut = batcher.start().submit(image, instruction, joints)
            reply = await asyncio.wait_for(asyncio.wrap_future(fut), request_timeout_s)
            action, info, batch_size = reply.action, reply.info, reply.batch_size
        except QueueFull as err:
            return error(429, str(err), t0)
        except (ValueError, TypeError) as err:
            return error(422, str(err), t0)
        except (asyncio.TimeoutError, TimeoutError):
            fut.cancel()
            action, info = held(joints, f"server: no answer within request_timeout_s={request_timeout_s}")
        except Exception as err:  # noqa: BLE001 - fail closed: the safe action, never a 500
            action, info = held(joints, f"server: {type(err).__name__}: {err}")
        fallback = bool(info.get("fallback", False))
        v = verdict(info, grid)
        metrics.frame(bool(v and v["erased"]), fallback)
        body = {"action": jsonable(np.asarray(action, np.float64)), "fallback": fallback,
                "fallback_reason": str(info.get("fallback_reason", "")), "defense": name, "verdict": v,
                "batch_size": batch_size, "latency_ms": round(1000 * (time.perf_counter() - t0), 3)}
        metrics.request("/act", 200, time.perf_counter() - t0)
        return JSONResponse(body)

    @app.get("/health")
    async def health():
        ok = batcher.running
        metrics.request("/health", 200 if ok else 503)
        size = predictor._image_size()
        return JSONResponse({"status": "ok" if ok else "stopped", **jsonable(meta), "dof": predictor.dof,
                             "image_size": list(size) if size else None, "max_batch": batcher.config.max_batch,
                             "max_wait_ms": batcher.config.max_wait_ms}, status_code=200 if ok else 503)

    @app.get("/metrics")
    async def metrics_text():
        metrics.request("/metrics", 200)
        return Response(metrics.render(), media_type=metrics.content_type)

    return app
