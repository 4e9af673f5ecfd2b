"""The closed loop's Python side against real MetaWorld: the recorder's logs and their
crash-safety, and the evaluator's failure rules (step limit, server restart, seed overlap).
The evaluator talks through the real openpi-client to a stand-in server speaking openpi's
protocol, so each rule can be forced; `make sim-quick` runs the whole loop against quovla serve.

    .venv-sim/bin/python -m pytest -q sim/tests
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from openpi_client import msgpack_numpy
from websockets.sync.server import serve

from sim.quovla_sim import evaluate, record
from sim.quovla_sim.ros2_log import EpisodeLog, TOPICS
from sim.quovla_sim.scene import Cell

ROOT = Path(__file__).resolve().parents[2]


def read_log(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, decoded in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out


def test_a_recorded_episode_is_a_complete_ros2_log_without_the_goal_in_the_state(tmp_path):
    r = record.record_one(tmp_path, "push-v3", 3)
    assert r["kept"], r
    path = tmp_path / record.log_name("push-v3", 3)
    msgs = read_log(path)
    assert set(msgs) == set(TOPICS)
    n = r["frames"]
    for topic in TOPICS:
        assert len(msgs[topic]) == (1 if topic == "/task" else n), topic
    assert msgs["/task"][0][1].data == "push the puck to the green goal"
    img = msgs["/camera/scene/image_raw"][0][1]
    assert (img.height, img.width, img.encoding, img.step) == (64, 64, "rgb8", 192)
    # The state is the hand and the gripper: replaying the seed gives the same first state, and
    # neither the puck's nor the goal's position appears in any state message.
    cell = Cell("push-v3")
    cell.reset(3)
    p = msgs["/robot/ee_position"][0][1].point
    g = msgs["/robot/gripper/joint_states"][0][1]
    np.testing.assert_allclose([p.x, p.y, p.z, g.position[0]], cell.state())
    hidden = np.concatenate([cell.obs[4:7], cell.env._target_pos])
    for _, m in msgs["/robot/ee_position"]:
        assert not np.isin(np.round([m.point.x, m.point.y, m.point.z], 9), np.round(hidden, 9)).any()
    assert len(msgs["/robot/gripper/joint_states"][0][1].position) == 1
    cell.close()
    times = [t for t, _ in msgs["/robot/command"]]
    assert np.all(np.diff(times) == 50_000_000)


def test_a_killed_recorder_leaves_no_log_and_the_next_run_resumes(tmp_path):
    # A child writes half an episode, then dies by SIGKILL before the log is closed.
    child = (
        "import sys, os, signal, numpy as np\n"
        "from sim.quovla_sim.ros2_log import EpisodeLog\n"
        "from pathlib import Path\n"
        f"log = EpisodeLog(Path({str(tmp_path)!r}) / 'reach-v3' / 'seed_000000.mcap', {{'task': 'reach-v3'}})\n"
        "log.task('reach the red goal', 1)\n"
        "img = np.zeros((64, 64, 3), np.uint8)\n"
        "for i in range(5):\n"
        "    log.frame(1 + i, {'scene': img, 'side': img}, np.zeros(4), np.zeros(4))\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    p = subprocess.run([sys.executable, "-c", child], cwd=ROOT)
    assert p.returncode == -signal.SIGKILL
    folder = tmp_path / "reach-v3"
    assert not (folder / "seed_000000.mcap").exists()
    assert (folder / "seed_000000.mcap.part").exists()
    assert record.main(["--out", str(tmp_path), "--episodes", "2", "--tasks", "reach-v3", "--workers", "1"]) == 0
    assert sorted(f.name for f in folder.iterdir()) == ["seed_000000.mcap", "seed_000001.mcap"]
    summary = json.loads((tmp_path / "record.json").read_text())
    assert summary["tasks"]["reach-v3"]["kept_seeds"] == [0, 1]


def test_an_exception_while_logging_discards_the_partial_log(tmp_path):
    log = EpisodeLog(tmp_path / "x.mcap", {})
    with pytest.raises(TypeError):
        log.frame(0, {"scene": np.zeros((64, 64, 3), np.uint8)}, np.zeros(4), None)
    log.discard()
    assert list(tmp_path.iterdir()) == []


class StandInServer:
    """openpi's protocol (metadata on connect, msgpack observation → actions), answering a
    constant chunk; `drop_after` closes the connection at that request, once; `stall_at`
    leaves that request unanswered, once."""

    def __init__(self, actions: np.ndarray, drop_after: int | None = None, stall_at: int | None = None) -> None:
        self.actions = actions.astype(np.float32)
        self.drop_after = drop_after
        self.stall_at = stall_at
        self.requests = 0
        self.observations: list[dict] = []
        self._server = serve(self._handler, "127.0.0.1", 0, compression=None, max_size=None, process_request=self._http)
        self.url = f"ws://127.0.0.1:{self._server.socket.getsockname()[1]}"
        threading.Thread(target=self._server.serve_forever, daemon=True).start()

    def _http(self, connection, request):
        if request.path == "/healthz":
            return connection.respond(200, "OK\n")
        return None

    def _handler(self, ws):
        ws.send(msgpack_numpy.packb({"action_horizon": len(self.actions)}))
        for message in ws:
            self.requests += 1
            self.observations.append(msgpack_numpy.unpackb(message))
            if self.drop_after is not None and self.requests == self.drop_after:
                self.drop_after = None
                ws.close()
                return
            if self.stall_at is not None and self.requests == self.stall_at:
                self.stall_at = None
                continue  # never answers this one; the client must give up on it
            ws.send(msgpack_numpy.packb({"actions": self.actions}))

    def close(self):
        self._server.shutdown()


def run_eval(tmp_path, server, *extra) -> dict:
    out = tmp_path / "eval.json"
    args = ["--url", server.url, "--out", str(out), "--tasks", "reach-v3", "--episodes", "1", "--videos", "0"]
    assert evaluate.main(args + list(extra)) == 0
    return json.loads(out.read_text())


def test_an_episode_that_reaches_the_step_limit_is_a_failure(tmp_path):
    server = StandInServer(np.zeros((10, 4)))
    try:
        r = run_eval(tmp_path, server, "--replan-steps", "5")
    finally:
        server.close()
    t = r["tasks"]["reach-v3"]
    assert t["successes"] == 0 and t["success_rate"] == 0.0
    ep = t["episodes_detail"][0]
    assert ep["steps"] == t["max_control_steps"] == 125
    assert server.requests == 25  # one query per 5 executed actions
    obs = server.observations[0]
    assert set(obs) == {"observation/image", "observation/side", "observation/state", "prompt"}
    assert obs["observation/image"].shape == (64, 64, 3) and obs["observation/image"].dtype == np.uint8
    assert obs["observation/state"].shape == (4,) and obs["prompt"] == "reach the red goal"


def test_the_evaluator_reconnects_after_a_dropped_connection_and_reruns_the_episode(tmp_path):
    server = StandInServer(np.zeros((10, 4)), drop_after=3)
    try:
        r = run_eval(tmp_path, server, "--blind")
    finally:
        server.close()
    t = r["tasks"]["reach-v3"]
    assert t["retried_episodes"] == 1 and r["reconnects"] == 1
    assert t["episodes_detail"][0]["retries"] == 1
    # The episode ran again from its start: 3 requests lost, then all 25 of a full episode.
    assert server.requests == 3 + 25
    assert all((o["observation/image"] == 128).all() for o in server.observations)


def test_an_unanswered_query_times_out_and_the_episode_reruns(tmp_path):
    server = StandInServer(np.zeros((10, 4)), stall_at=2)
    try:
        r = run_eval(tmp_path, server, "--infer-timeout", "1")
    finally:
        server.close()
    t = r["tasks"]["reach-v3"]
    assert t["episodes_detail"][0]["retries"] == 1 and t["episodes"] == 1
    assert server.requests == 2 + 25


def test_seeds_used_for_recording_are_refused(tmp_path):
    (tmp_path / "record.json").write_text(json.dumps({"tasks": {"reach-v3": {"kept_seeds": [7], "dropped_seeds": []}}}))
    with pytest.raises(SystemExit):
        evaluate.main(["--expert", "--out", str(tmp_path / "e.json"), "--tasks", "reach-v3",
                       "--seed-start", "5", "--episodes", "3", "--record-json", str(tmp_path / "record.json")])
    assert not (tmp_path / "e.json").exists()


def test_the_expert_succeeds_on_held_out_seeds(tmp_path):
    out = tmp_path / "expert.json"
    assert evaluate.main(["--expert", "--out", str(out), "--tasks", "reach-v3", "--episodes", "3", "--videos", "1"]) == 0
    r = json.loads(out.read_text())
    assert r["tasks"]["reach-v3"]["successes"] == 3
    assert len(list((tmp_path / "expert-videos").glob("*.gif"))) == 1


def test_parallel_evaluators_cover_every_seed_once(tmp_path):
    server = StandInServer(np.zeros((10, 4)))
    try:
        r = run_eval(tmp_path, server, "--episodes", "3", "--jobs", "2")
    finally:
        server.close()
    t = r["tasks"]["reach-v3"]
    assert [e["seed"] for e in t["episodes_detail"]] == [100000, 100001, 100002]
    assert server.requests == 3 * 25
    assert r["latency_ms"]["n"] == 3 * 25


def test_hold_logs_that_many_control_steps_past_the_first_success(tmp_path):
    plain = record.record_one(tmp_path / "a", "reach-v3", 4)
    held = record.record_one(tmp_path / "b", "reach-v3", 4, hold=3)
    assert plain["kept"] and held["kept"]
    assert held["frames"] == plain["frames"] + 3
    assert record.logged_frames(tmp_path / "b" / record.log_name("reach-v3", 4)) == held["frames"]
