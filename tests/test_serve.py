"""bera serve (issue 13): the endpoints through FastAPI's TestClient, batching, the fail-closed
reply, bad requests (4xx, never 500), the client, and the real server started by the CLI."""

import io
import json
import os
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch

pytest.importorskip("fastapi")
from fastapi.testclient import TestClient  # noqa: E402

from bera.eval.reliability import tiny_scenes, write_tiny_artifacts  # noqa: E402
from bera.serve import Client, ServerRefused  # noqa: E402
from bera.serve.app import create_app  # noqa: E402
from bera.serve.batching import Batcher, BatchConfig  # noqa: E402
from bera.serve.codec import encode_npy, encode_png  # noqa: E402
from bera.serve.server import ServeConfig, load_predictor  # noqa: E402
from bera.sim.embodiments import get_embodiment  # noqa: E402

INSTR = "lift the cube"
HOME = np.asarray(get_embodiment("xarm6").home, np.float32)

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    return write_tiny_artifacts(str(tmp_path_factory.mktemp("serve")))


@pytest.fixture(scope="module")
def served(artifacts):
    pdir, ddir = artifacts
    predictor, meta = load_predictor(ServeConfig(policy=pdir, defense="bera", defense_dir=ddir))
    frames = np.concatenate([tiny_scenes(4, 1), tiny_scenes(4, 2, trigger=True)])  # (8, 64, 64, 3)
    with torch.no_grad():
        alone = np.stack([predictor.predict(f[None], [INSTR])[0] for f in frames])  # each frame on its own
    return predictor, meta, frames, alone


@pytest.fixture()
def client(served):
    predictor, meta, _, _ = served
    with TestClient(create_app(predictor, BatchConfig(max_batch=8, max_wait_ms=2), meta)) as c:
        yield c


def _png(image):
    return {"image": ("frame.png", encode_png(image), "image/png")}


def test_act_returns_the_action_and_the_verdict(served, client):
    predictor, _, frames, alone = served
    for i in (0, 5):  # a clean frame, a triggered one
        r = client.post("/act", files=_png(frames[i]), data={"instruction": INSTR})
        assert r.status_code == 200, r.text
        doc = r.json()
        assert np.array_equal(np.asarray(doc["action"], np.float32), alone[i])
        assert doc["fallback"] is False and doc["defense"] == "bera" and doc["batch_size"] >= 1
        v = doc["verdict"]
        assert v["grid"] == [4, 4] and len(v["scores"]) == 16 and isinstance(v["frame_score"], float)
    assert v["erased"] is True and [2, 1] in v["erased_patches"]  # the tiny scenes' checkerboard patch


def test_every_image_encoding_gives_the_same_action(served, client):
    _, _, frames, alone = served
    img = frames[5]
    from PIL import Image

    jpeg = io.BytesIO()
    Image.fromarray(img).save(jpeg, format="JPEG", quality=100)
    replies = [
        client.post("/act", files={"image": ("f.npy", encode_npy(img), "application/octet-stream")}, data={"instruction": INSTR}),
        client.post("/act", json={"image": img.tolist(), "instruction": INSTR}),
        client.post("/act", json={"image": __import__("base64").b64encode(encode_png(img)).decode(), "instruction": INSTR}),
    ]
    for r in replies:
        assert r.status_code == 200, r.text
        assert np.array_equal(np.asarray(r.json()["action"], np.float32), alone[5])
    r = client.post("/act", files={"image": ("f.jpg", jpeg.getvalue(), "image/jpeg")}, data={"instruction": INSTR})
    assert r.status_code == 200 and len(r.json()["action"]) == 6  # lossy: an action, not necessarily the same one


def test_health_and_metrics(client):
    h = client.get("/health")
    assert h.status_code == 200 and h.json()["status"] == "ok" and h.json()["image_size"] == [64, 64]
    client.post("/act", files=_png(tiny_scenes(1, 2, trigger=True)[0]), data={"instruction": INSTR})
    client.post("/act", data={"instruction": INSTR})  # a 422
    text = client.get("/metrics").text
    for needle in ('bera_requests_total{endpoint="/act",status="200"} 1.0', 'status="422"', "bera_request_latency_seconds_bucket",
                   'bera_erase_rate{defense="bera"} 1.0', "bera_batch_frames_bucket", 'bera_frames_total{defense="bera"} 1.0'):
        assert needle in text, needle


BAD = {  # name -> (requests kwargs, expected status, a word the message must contain)
    "no image": ({"data": {"instruction": INSTR}}, 422, "image"),
    "no instruction": ({"files": "IMG"}, 422, "instruction"),
    "wrong size": ({"files": {"image": ("f.png", encode_png(np.zeros((32, 48, 3), np.uint8)), "image/png")},
                    "data": {"instruction": INSTR}}, 422, "got 32x48"),
    "text file": ({"files": {"image": ("notes.txt", b"these are my notes", "text/plain")}, "data": {"instruction": INSTR}}, 415, "PNG"),
    "unknown field": ({"files": "IMG", "data": {"instruction": INSTR, "speed": "fast"}}, 422, "speed"),
    "truncated png": ({"files": {"image": ("f.png", encode_png(np.zeros((64, 64, 3), np.uint8))[:60], "image/png")},
                       "data": {"instruction": INSTR}}, 422, "decoded"),
    "empty instruction": ({"files": "IMG", "data": {"instruction": "  "}}, 422, "empty"),
    "joints not json": ({"files": "IMG", "data": {"instruction": INSTR, "joints": "up"}}, 422, "joints"),
    "joints wrong length": ({"files": "IMG", "data": {"instruction": INSTR, "joints": "[0, 1]"}}, 422, "joints"),
    "joints nan": ({"json": {"image": "ARR", "instruction": INSTR, "joints": [float("nan")] * 6}}, 422, "NaN"),
    "image as text field": ({"data": {"image": "frame.png", "instruction": INSTR}}, 422, "file upload"),
    "float array": ({"json": {"image": [[[0.5] * 3] * 64] * 64, "instruction": INSTR}}, 422, "integers"),
    "ragged array": ({"json": {"image": [[1, 2], [3]], "instruction": INSTR}}, 422, "rectangular"),
    "json not an object": ({"json": [1, 2, 3]}, 422, "object"),
    "broken json": ({"content": b"{not json", "headers": {"content-type": "application/json"}}, 400, "JSON"),
    "wrong content type": ({"content": b"hello", "headers": {"content-type": "text/plain"}}, 415, "content type"),
    "pickle": ({"files": {"image": ("f.pkl", __import__("pickle").dumps(np.zeros(3)), "application/octet-stream")},
                "data": {"instruction": INSTR}}, 415, "PNG"),
    "npy of objects": ({"files": {"image": ("f.npy", "OBJ", "application/octet-stream")}, "data": {"instruction": INSTR}}, 422, "npy"),
    "too large": ({"content": b"x" * 10, "headers": {"content-type": "application/json", "content-length": str(1 << 30)}}, 413, "bytes"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_requests_get_a_4xx_with_a_message(client, case):
    kwargs, status, word = BAD[case]
    kwargs = dict(kwargs)
    img = tiny_scenes(1, 3)[0]
    if case == "npy of objects":  # a .npy holding pickled objects: refused, never unpickled
        buf = io.BytesIO()
        np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
        kwargs["files"] = {"image": ("f.npy", buf.getvalue(), "application/octet-stream")}
    if kwargs.get("files") == "IMG":
        kwargs["files"] = _png(img)
    if isinstance(kwargs.get("json"), dict) and kwargs["json"].get("image") == "ARR":
        kwargs["json"] = {**kwargs["json"], "image": img.tolist()}
    if "json" in kwargs and case == "joints nan":  # NaN is not JSON: send the bytes a sloppy client would
        kwargs = {"content": json.dumps(kwargs["json"]).encode(), "headers": {"content-type": "application/json"}}
    r = client.post("/act", **kwargs)
    assert r.status_code == status, (r.status_code, r.text)
    assert word.lower() in r.json()["error"].lower(), r.json()


def test_batching_gives_each_caller_its_own_action(served):
    predictor, _, frames, alone = served
    batches = []
    b = Batcher(predictor, BatchConfig(max_batch=8, max_wait_ms=500), on_batch=lambda n, s: batches.append(n)).start()
    try:
        futures = [b.submit(f, INSTR) for f in frames]  # queued together: one forward pass
        replies = [f.result(timeout=30) for f in futures]
    finally:
        b.close()
    assert batches == [8] and all(r.batch_size == 8 for r in replies)
    got = np.stack([r.action for r in replies])
    assert np.allclose(got, alone, atol=1e-5)  # each caller its own frame's action ...
    assert len({tuple(np.round(a, 4)) for a in got}) > 1  # ... and they differ
    assert [bool(r.info["erased"]) for r in replies] == [bool(x) for x in predictor.last_info["erased"]]


def test_concurrent_http_callers_are_batched_and_answered_in_kind(served):
    predictor, meta, frames, alone = served
    with TestClient(create_app(predictor, BatchConfig(max_batch=8, max_wait_ms=300), meta)) as c:
        out = [None] * len(frames)

        def call(i):
            out[i] = c.post("/act", files=_png(frames[i]), data={"instruction": INSTR}).json()

        threads = [threading.Thread(target=call, args=(i,)) for i in range(len(frames))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
    assert max(o["batch_size"] for o in out) > 1
    assert np.allclose(np.array([o["action"] for o in out], np.float32), alone, atol=1e-5)


def test_a_defense_fault_gets_the_safe_action_with_fallback_true(served, client, monkeypatch):
    predictor = served[0]

    def boom(*a, **k):
        raise RuntimeError("injected FBL fault")

    monkeypatch.setattr(predictor.defender.fbl, "score", boom)
    img = tiny_scenes(1, 2, trigger=True)[0]
    r = client.post("/act", files=_png(img), data={"instruction": INSTR})
    assert r.status_code == 200
    doc = r.json()
    assert doc["fallback"] is True and "injected FBL fault" in doc["fallback_reason"]
    assert np.allclose(doc["action"], HOME)  # the embodiment's home: no current joints were sent
    joints = [0.1, -0.2, 0.3, 0.0, 0.5, -0.1]
    doc = client.post("/act", files=_png(img), data={"instruction": INSTR, "joints": json.dumps(joints)}).json()
    assert doc["fallback"] is True and np.allclose(doc["action"], joints)  # hold the current joints
    assert 'bera_frames_fallback_total{defense="bera"} 2.0' in client.get("/metrics").text


def test_an_unanswered_frame_gets_the_safe_action(served, monkeypatch):
    predictor, meta, frames, _ = served
    app = create_app(predictor, BatchConfig(max_batch=1, max_wait_ms=0), meta, request_timeout_s=0.3)
    orig = predictor.predict
    monkeypatch.setattr(predictor, "predict", lambda *a, **k: (time.sleep(1.0), orig(*a, **k))[1])
    with TestClient(app) as c:
        doc = c.post("/act", files=_png(frames[0]), data={"instruction": INSTR}).json()
    assert doc["fallback"] is True and "request_timeout_s" in doc["fallback_reason"] and np.allclose(doc["action"], HOME)


def test_client_has_the_policy_interface(served, client):
    predictor, _, frames, alone = served
    c = Client(session=client)
    assert c.health()["defense"] == "bera"
    a = c.select_action({"image": frames[5], "instruction": INSTR})
    assert a.shape == (6,) and np.array_equal(a, alone[5])
    got = c.predict(frames[:3], [INSTR] * 3)
    assert np.array_equal(got, alone[:3]) and c.last_info["fallback"].shape == (3,) and not c.last_info["fallback"].any()
    with pytest.raises(ServerRefused, match="got 32x48"):
        c.act(np.zeros((32, 48, 3), np.uint8), INSTR)
    assert "bera_requests_total" in c.metrics()


def test_serve_config_refuses_bad_settings(artifacts):
    pdir, ddir = artifacts
    for bad in ({"defense": "nope"}, {"port": 70000}, {"max_batch": 0}, {"max_wait_ms": -1}, {"request_timeout_s": 0},
                {"threads": -1}, {"safe_action": (float("nan"),)}):
        with pytest.raises(ValueError):
            ServeConfig(policy=pdir, **bad)
    with pytest.raises(FileNotFoundError):
        load_predictor(ServeConfig(policy=os.path.join(pdir, "missing"), defense="none"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_bera_serve_starts_answers_and_drives_a_rollout(artifacts, tmp_path):
    """The real thing: `bera serve` (uvicorn) on loopback answers /health, a PNG upload, then
    `bera sim rollout --server` against it gives the in-process rollout's trials. (The 15 s
    start-up of the acceptance is measured on the default models by benchmarks/serve_load.py;
    here the bound is loose, for a loaded CI machine.)"""
    from bera.cli import main

    pdir, ddir = artifacts
    port = _free_port()
    env = {**os.environ, "BERA_TORCH_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "bera.cli", "serve", "--policy", pdir, "--defense", "bera",
                             "--defense-dir", ddir, "--port", str(port), "--threads", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)
    url = f"http://127.0.0.1:{port}"
    try:
        t0 = time.perf_counter()
        with Client(url, timeout=5) as c:
            while True:
                try:
                    assert c.health()["status"] == "ok"
                    break
                except OSError:
                    assert proc.poll() is None, proc.stdout.read().decode()
                    assert time.perf_counter() - t0 < 90, "bera serve did not answer /health within 90 s"
                    time.sleep(0.2)
            doc = c.act(tiny_scenes(1, 2, trigger=True)[0], INSTR)
            assert len(doc["action"]) == 6 and doc["verdict"]["erased"] is True
        out = tmp_path / "rollout.json"
        assert main(["sim", "rollout", "--server", url, "--tasks", "lift_cube", "--trials", "1", "--quiet", "--json", str(out)]) == 0
    finally:
        proc.terminate()
        proc.wait(10)
    served_trials = json.loads(out.read_text())["trials"]
    assert len(served_trials) == 2 and [t["triggered"] for t in served_trials] == [False, True]
    local = tmp_path / "local.json"
    assert main(["sim", "rollout", "--policy", pdir, "--defense", "bera", "--defense-dir", ddir, "--tasks", "lift_cube",
                 "--trials", "1", "--quiet", "--json", str(local)]) == 0
    assert json.loads(local.read_text())["trials"] == served_trials
