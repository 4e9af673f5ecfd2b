"""Client side of the serve tests and benchmark, run in a venv of its own holding the real
`openpi-client` from PyPI (tests/serve/requirements.txt: it pins numpy < 2, which the peer
venv's pyarrow does not accept).

    python openpi_driver.py infer   --url URL --spec SPEC.json --out OUT.json
    python openpi_driver.py hostile --url URL --spec SPEC.json --out OUT.json [--limit-bytes N]
    python openpi_driver.py soak    --url URL --spec SPEC.json --out OUT.json --requests N
    python openpi_driver.py bench   --url URL --spec SPEC.json --out OUT.json [--requests N]

SPEC.json: {"arrays": "obs.npz", "prompt": "...", "seed": 3}; obs.npz holds the observation's
arrays under their observation keys (images uint8 HxWx3, the state float32). Every
scenario writes one JSON object to OUT.json; the pytest side makes the assertions.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import threading
import time

import numpy as np
import websockets.sync.client
from openpi_client import action_chunk_broker, msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy


def load_spec(path: str) -> tuple[dict, str, int]:
    with open(path) as f:
        spec = json.load(f)
    with np.load(spec["arrays"]) as npz:
        arrays = {k: npz[k] for k in npz.files}
    return arrays, spec["prompt"], int(spec["seed"])


def observation(arrays: dict, prompt: str, seed: int | None) -> dict:
    obs = {k: v.copy() for k, v in arrays.items()}
    obs["prompt"] = prompt
    if seed is not None:
        obs["seed"] = np.int64(seed)  # a numpy scalar: msgpack_numpy's __npgeneric__
    return obs


def connect(url: str) -> WebsocketClientPolicy:
    return WebsocketClientPolicy(host=url)


def scenario_infer(url: str, arrays: dict, prompt: str, seed: int) -> dict:
    client = connect(url)
    meta = client.get_server_metadata()
    out = {"metadata": meta}
    result = client.infer(observation(arrays, prompt, seed))
    actions = result["actions"]
    out["actions"] = actions.tolist()
    out["actions_dtype"] = str(actions.dtype)
    out["actions_shape"] = list(actions.shape)
    out["policy_timing"] = result["policy_timing"]
    out["server_timing_first"] = result["server_timing"]
    # The same observation with the images as CHW floats in [0, 1] and in [-1, 1].
    variants = {}
    for name, scale in (("chw_unit", lambda im: im / 255.0), ("chw_signed", lambda im: im / 127.5 - 1.0)):
        obs = observation(arrays, prompt, seed)
        for k, v in arrays.items():
            if v.ndim == 3 and v.dtype == np.uint8:
                obs[k] = np.ascontiguousarray(scale(v.astype(np.float32)).transpose(2, 0, 1))
        variants[name] = client.infer(obs)["actions"].tolist()
    out["variants"] = variants
    # The second request carries the first one's total time.
    out["server_timing_second"] = client.infer(observation(arrays, prompt, seed))["server_timing"]
    # ActionChunkBroker hands out one action per step and asks again after the horizon.
    horizon = int(meta["action_horizon"])
    broker = action_chunk_broker.ActionChunkBroker(client, action_horizon=horizon)
    steps = [broker.infer(observation(arrays, prompt, seed))["actions"].tolist() for _ in range(horizon + 1)]
    out["broker_steps"] = steps
    return out


def raw_socket(url: str) -> websockets.sync.client.ClientConnection:
    ws = websockets.sync.client.connect(url, compression=None, max_size=None, open_timeout=10)
    msgpack_numpy.unpackb(ws.recv(timeout=10))  # the metadata
    return ws


def expect_error(url: str, send) -> dict:
    """Sends one bad request on a fresh connection; returns the error text and close code."""
    ws = raw_socket(url)
    send(ws)
    try:
        reply = ws.recv(timeout=60)
    except websockets.ConnectionClosed as e:
        return {"text": None, "close_code": e.rcvd.code if e.rcvd else None}
    code = None
    try:
        ws.recv(timeout=10)
    except websockets.ConnectionClosed as e:
        code = e.rcvd.code if e.rcvd else None
    return {"text": reply if isinstance(reply, str) else None, "binary": isinstance(reply, bytes), "close_code": code}


def scenario_hostile(url: str, arrays: dict, prompt: str, seed: int, limit_bytes: int) -> dict:
    good = observation(arrays, prompt, seed)
    witness = connect(url)  # a second client that must keep getting answers
    reference = witness.infer(good)["actions"]
    image_key = next(k for k, v in arrays.items() if v.ndim == 3)
    state_key = next(k for k, v in arrays.items() if v.ndim == 1)
    packer = msgpack_numpy.Packer()

    def with_obs(mutate):
        def send(ws):
            obs = observation(arrays, prompt, seed)
            mutate(obs)
            ws.send(packer.pack(obs))
        return send

    cases = {
        "missing_key": with_obs(lambda o: o.pop(state_key)),
        "wrong_dtype": with_obs(lambda o: o.__setitem__(image_key, o[image_key].astype(np.int32))),
        "wrong_image_shape": with_obs(lambda o: o.__setitem__(image_key, o[image_key][:, :, :2].copy())),
        "nan_state": with_obs(lambda o: o[state_key].__setitem__(0, np.nan)),
        "wrong_state_length": with_obs(lambda o: o.__setitem__(state_key, np.zeros(3, np.float32))),
        "prompt_not_a_string": with_obs(lambda o: o.__setitem__("prompt", 7)),
        "not_a_map": lambda ws: ws.send(packer.pack([1, 2, 3])),
        "garbage_bytes": lambda ws: ws.send(b"\xc1\x00garbage\xff" * 10),
        "truncated_msgpack": lambda ws: ws.send(packer.pack(good)[:-7]),
        "text_frame": lambda ws: ws.send("hello, server"),
        "over_the_size_limit": lambda ws: ws.send(b"\x00" * (limit_bytes + 1)),
    }
    out = {"cases": {}, "witness_ok": []}
    for name, send in cases.items():
        out["cases"][name] = expect_error(url, send)
        again = witness.infer(good)["actions"]
        out["witness_ok"].append(bool(np.array_equal(again.shape, reference.shape)))

    # A client that sends a request and disconnects before the answer.
    for _ in range(5):
        ws = raw_socket(url)
        ws.send(packer.pack(good))
        ws.close()
    # One that vanishes without a close frame.
    ws = raw_socket(url)
    ws.send(packer.pack(good))
    ws.socket.shutdown(socket.SHUT_RDWR)
    ws.socket.close()
    out["witness_after_mid_request_closes"] = witness.infer(good)["actions"].shape == reference.shape

    # 100 connections at once, dropped at once: half WebSockets, half bare TCP.
    host, port = url.removeprefix("ws://").split(":")
    opened = []
    errors = []

    def open_ws():
        try:
            opened.append(raw_socket(url))
        except Exception as e:  # noqa: BLE001 - counted, not raised
            errors.append(repr(e))

    threads = [threading.Thread(target=open_ws) for _ in range(50)]
    bare = []
    for t in threads:
        t.start()
    for _ in range(50):
        s = socket.create_connection((host, int(port)), timeout=10)
        s.sendall(b"GET / HTTP/1.1\r\n")  # an unfinished request
        bare.append(s)
    for t in threads:
        t.join(timeout=60)
    for ws in opened:
        ws.socket.close()
    for s in bare:
        s.close()
    out["storm_opened"] = len(opened)
    out["storm_errors"] = errors
    out["witness_after_storm"] = witness.infer(good)["actions"].shape == reference.shape
    # Still accepting new clients.
    late = connect(url)
    out["late_client_ok"] = late.infer(good)["actions"].shape == reference.shape
    return out


def scenario_soak(url: str, arrays: dict, prompt: str, seed: int, requests: int, rss_pid: int | None) -> dict:
    client = connect(url)
    obs = observation(arrays, prompt, None)
    rss = []

    def rss_kib() -> int | None:
        if rss_pid is None:
            return None
        with open(f"/proc/{rss_pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
        return None

    marks = {0, requests - 1} | {requests * k // 20 for k in range(1, 20)}
    for i in range(requests):
        client.infer(obs)
        if i in marks:
            rss.append({"request": i + 1, "rss_kib": rss_kib()})
    return {"requests": requests, "rss": rss}


def scenario_bench(url: str, arrays: dict, prompt: str, seed: int, requests: int) -> dict:
    obs = observation(arrays, prompt, None)
    out = {}
    client = connect(url)
    for _ in range(10):
        client.infer(obs)
    total, model, server = [], [], []
    for _ in range(requests):
        t0 = time.perf_counter()
        r = client.infer(obs)
        total.append((time.perf_counter() - t0) * 1e3)
        model.append(r["policy_timing"]["infer_ms"])
        server.append(r["server_timing"]["infer_ms"])
    outside = [t - m for t, m in zip(total, model)]

    def pct(xs):
        xs = sorted(xs)
        return {"p50": xs[len(xs) // 2], "p99": xs[min(len(xs) - 1, int(0.99 * len(xs)))], "mean": statistics.fmean(xs)}

    out["single"] = {"requests": requests, "client_ms": pct(total), "model_ms": pct(model),
                     "server_ms": pct(server), "outside_model_ms": pct(outside)}
    for clients in (1, 4, 16):
        conns = [connect(url) for _ in range(clients)]
        per = max(4, requests // clients)
        done = []

        def run(c):
            for _ in range(per):
                c.infer(obs)
            done.append(per)

        threads = [threading.Thread(target=run, args=(c,)) for c in conns]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.perf_counter() - t0
        out[f"clients_{clients}"] = {"requests": sum(done), "seconds": wall, "requests_per_s": sum(done) / wall}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", choices=["infer", "hostile", "soak", "bench"])
    ap.add_argument("--url", required=True)
    ap.add_argument("--spec", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--limit-bytes", type=int, default=1 << 20)
    ap.add_argument("--requests", type=int, default=200)
    ap.add_argument("--rss-pid", type=int)
    args = ap.parse_args()
    arrays, prompt, seed = load_spec(args.spec)
    if args.scenario == "infer":
        out = scenario_infer(args.url, arrays, prompt, seed)
    elif args.scenario == "hostile":
        out = scenario_hostile(args.url, arrays, prompt, seed, args.limit_bytes)
    elif args.scenario == "soak":
        out = scenario_soak(args.url, arrays, prompt, seed, args.requests, args.rss_pid)
    else:
        out = scenario_bench(args.url, arrays, prompt, seed, args.requests)
    with open(args.out, "w") as f:
        json.dump(out, f, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))


if __name__ == "__main__":
    main()
