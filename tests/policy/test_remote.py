"""The remote policy split with its real parts: the wire format, ``serve-policy`` in a
subprocess on 127.0.0.1, the twin's episode engine, and faults on either side.

One token-protected ``serve-policy`` serves the module (``server``) and is never killed; the
tests that kill a server use ``spare`` (restarted for the next one that needs it) or start
their own (``run`` mid-episode). In-process :class:`PolicyServer` s (port 0) wrap the cell's policy
with scripted faults. Every client is closed before its server stops.
"""

import contextlib
import json
import math
import os
import re
import socket
import subprocess
import sys
import time
from dataclasses import replace

import msgpack
import numpy as np
import pytest
import torch

from reconvla_ur5 import cli
from reconvla_ur5.control.build import load_policy, load_reliability
from reconvla_ur5.control.config import load_config
from reconvla_ur5.control.episode import run_episodes, run_twin_episode
from reconvla_ur5.control.records import EVENT_FAULT, EVENT_POLICY_TIMEOUT
from reconvla_ur5.policy.compact import CompactFlowPolicy
from reconvla_ur5.policy.noise import SeededNoise
from reconvla_ur5.policy.protocol import Candidates, Observation, PolicyTimeout
from reconvla_ur5.policy.remote import wire
from reconvla_ur5.policy.remote.client import PolicyUnavailable, RemotePolicy, RemotePolicyError
from reconvla_ur5.policy.remote.server import PolicyServer, checkpoint_sha256, policy_metadata
from support.cells import LATENT, make_cell
from support.policy_server import PolicyServerProcess, start_policy_server

TOKEN = "remote-test-token"
K = 3
TASK = "wipes_near_red_cup"
CAMERAS = ("scene", "wrist")


# ---------------------------------------------------------------------------- fixtures, helpers
@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    return make_cell(tmp_path_factory.mktemp("cell"))


@pytest.fixture(scope="module")
def server(cell):
    """``serve-policy --token`` on loopback, serving the cell's compact policy to the module."""
    with start_policy_server(cell / "sim.toml", token=TOKEN) as s:
        yield s


@pytest.fixture(scope="module")
def compact(cell):
    return CompactFlowPolicy.from_checkpoint(cell / "ckpt")


def local_cfg(cell):
    return load_config(cell / "sim.toml").replace("reliability", k=K)


def remote_cfg(cell, port, **policy):
    fields = {"kind": "remote", "host": "127.0.0.1", "port": port, "token": TOKEN, "timeout_s": 4.0, **policy}
    return local_cfg(cell).replace("policy", **fields)


def write_remote_toml(cell, path, port, **fields):
    """The cell's sim.toml with ``[policy]`` naming a server (a file, for subprocesses)."""
    text = (cell / "sim.toml").read_text()
    old = f'[policy]\nkind = "compact"\ncheckpoint = "{cell / "ckpt"}"\n'
    assert old in text
    body = {"kind": "remote", "host": "127.0.0.1", "port": port, **fields}
    new = "[policy]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in body.items())
    path.write_text(text.replace(old, new))
    return path


def observation(seed=0, h=48, w=64):
    rng = np.random.default_rng(seed)
    return Observation(images={c: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for c in CAMERAS},
                       state=np.array([0.45, 0.0, 0.30, math.sqrt(0.5), -math.sqrt(0.5), 0.0, 0.0, 0.0]),
                       instruction="move the wipes next to the red cup", stamp_s=1.5)


def gen(seed):
    """The loop's generator (a torch.Generator's state crosses the wire as well: the raw messages below)."""
    return SeededNoise(seed)


def assert_same_candidates(remote: Candidates, local: Candidates, latent_steps=1):
    assert remote.actions.dtype == np.float32 and remote.latents.dtype == np.float32
    np.testing.assert_array_equal(remote.actions, local.actions)
    np.testing.assert_array_equal(remote.latents, local.latents[:, :latent_steps])


def complete_lines(path):
    return path.read_text().count("\n") if path.is_file() else 0


def steps_of(folder):
    return [json.loads(line) for line in (folder / "steps.jsonl").read_text().splitlines()]


@contextlib.contextmanager
def closing_client(*args, **kwargs):
    client = RemotePolicy(*args, **kwargs)
    try:
        yield client
    finally:
        client.close()


def samples_fine(server, compact, token=TOKEN):
    """A proper client on ``server`` gets the in-process policy's exact candidates."""
    with closing_client(server.host, server.port, token=token) as client:
        assert_same_candidates(client.sample(observation(), K, gen(4)), compact.sample(observation(), K, gen(4)))


# ---------------------------------------------------------------------------- 1. the wire format
@pytest.mark.parametrize("dtype", wire.ALLOWED_DTYPES)
def test_each_allowed_dtype_round_trips_exactly(dtype):
    rng = np.random.default_rng(1)
    dt = np.dtype(dtype)
    if dt.kind == "f":
        arr = rng.normal(size=(3, 4, 5)).astype(dt)
        arr.flat[[0, 1, 2]] = [np.nan, np.inf, -0.0]
    elif dt.kind == "b":
        arr = rng.integers(0, 2, (3, 4, 5)).astype(bool)
    else:
        info = np.iinfo(dt)
        arr = rng.integers(info.min, info.max, (3, 4, 5), dtype=dt, endpoint=True)
        arr.flat[[0, 1]] = [info.min, info.max]
    msg = {"type": "t", "a": arr, "t": arr.transpose(2, 0, 1), "empty": arr[:0], "one": arr[0, 0, :1]}
    back = wire.unpack(wire.pack(msg))
    for key in ("a", "t", "empty", "one"):
        assert back[key].dtype == dt and back[key].shape == msg[key].shape
        assert back[key].tobytes() == np.ascontiguousarray(msg[key]).tobytes()  # bits, NaN and -0.0 included


def test_a_0d_array_keeps_its_shape():
    back = wire.unpack(wire.pack({"type": "t", "a": np.array(2.5, dtype="<f4")}))["a"]
    assert back.shape == () and back == np.float32(2.5)


def test_big_endian_arrays_travel_as_little_endian_with_the_same_values():
    arr = np.arange(6, dtype=">f8").reshape(2, 3) / 7
    back = wire.unpack(wire.pack({"type": "t", "a": arr}))["a"]
    assert back.dtype == np.dtype("<f8")
    np.testing.assert_array_equal(back, arr)


@pytest.mark.parametrize("arr", [np.array(["a", "bc"]), np.array([b"x"]), np.array([{"k": 1}, None], dtype=object),
                                 np.array([1 + 2j]), np.arange(3, dtype=np.uint32)],
                         ids=["str", "bytes", "object", "complex", "uint32"])
def test_arrays_that_cannot_travel_are_refused_at_pack(arr):
    with pytest.raises(TypeError, match="cannot travel"):
        wire.pack({"type": "t", "a": arr})


def test_other_objects_are_refused_at_pack():
    with pytest.raises(TypeError, match="cannot travel"):
        wire.pack({"type": "t", "x": object()})


def encoded_array(dtype="<f4", shape=(2, 3), data=None):
    data = bytes(24) if data is None else data
    return msgpack.packb({"type": "t", "a": {"__ndarray__": True, "dtype": dtype, "shape": shape, "data": data}})


@pytest.mark.parametrize("payload, match", [
    (encoded_array(data=bytes(23)), r"23 bytes do not hold a <f4 array of shape \[2, 3\]"),
    (encoded_array(data=bytes(28)), r"28 bytes do not hold"),
    (encoded_array(shape=(3, 3)), r"24 bytes do not hold a <f4 array of shape \[3, 3\]"),
    (encoded_array(dtype="<f8", shape=(2, 3)), r"24 bytes do not hold a <f8 array"),
    (encoded_array(data="text"), r"str bytes do not hold"),
    (encoded_array(dtype="|O"), r"dtype '\|O' not one of"),
    (encoded_array(dtype=">f4"), r"dtype '>f4' not one of"),
    (encoded_array(shape=[2, -3]), r"shape \[2, -3\] is not a list of non-negative integers"),
    (encoded_array(shape="2x3"), r"shape '2x3' is not a list"),
], ids=["short", "long", "wrong-shape", "wrong-dtype", "data-not-bytes", "object-dtype", "big-endian", "negative",
        "shape-str"])
def test_malformed_arrays_raise_wire_error(payload, match):
    with pytest.raises(wire.WireError, match=match):
        wire.unpack(payload)


@pytest.mark.parametrize("payload, match", [
    ("a text frame", "expected a binary msgpack frame, got text"),
    (msgpack.packb([1, 2, 3]), "must be a map with a string 'type'"),
    (msgpack.packb(7), "must be a map with a string 'type'"),
    (msgpack.packb({"id": 1}), "must be a map with a string 'type'"),
    (msgpack.packb({"type": 5}), "must be a map with a string 'type'"),
    (b"\xc1\xc1", "not a msgpack message"),
    (msgpack.packb({"type": "t"}) + b"\x01", "not a msgpack message"),
    (msgpack.packb({1: "int key", "type": "t"}), "not a msgpack message"),
], ids=["text", "list", "int", "no-type", "type-not-str", "garbage", "trailing-bytes", "int-key"])
def test_messages_that_are_not_protocol_maps_raise_wire_error(payload, match):
    with pytest.raises(wire.WireError, match=match):
        wire.unpack(payload)


# ---------------------------------------------------------------------------- 2. equality
def test_remote_episode_executes_the_in_process_actions_and_bounds(cell, server, tmp_path):
    runs = {}
    for name, cfg in (("local", local_cfg(cell)), ("remote", remote_cfg(cell, server.port))):
        summary = run_episodes(cfg, task_name=TASK, condition="standard", episodes=1, seed=3, out=tmp_path / name,
                               max_steps=6)
        folder = tmp_path / name / "episodes" / f"{TASK}-standard-cqr-s3"
        runs[name] = (summary["episodes"][0], steps_of(folder))
    (ep_l, steps_l), (ep_r, steps_r) = runs["local"], runs["remote"]
    assert len(steps_l) == len(steps_r) == 6 and ep_l["end_reason"] == ep_r["end_reason"]
    assert all(s["action"] is not None and s["event"] is None for s in steps_r)
    assert [s["action"] for s in steps_r] == [s["action"] for s in steps_l]
    assert [s["cqr_bounds"] for s in steps_r] == [s["cqr_bounds"] for s in steps_l]
    assert all(len(s["cqr_bounds"]) == K for s in steps_r)
    assert [s["chosen_index"] for s in steps_r] == [s["chosen_index"] for s in steps_l]
    assert [s["reported"]["tcp_pose_base"] for s in steps_r] == [s["reported"]["tcp_pose_base"] for s in steps_l]
    assert ep_r["scores"] == ep_l["scores"]
    assert "policy_round_trip" in steps_r[0]["timings_ms"] and "policy_round_trip" not in steps_l[0]["timings_ms"]


def test_reduced_pi0_served_from_its_folder_decides_like_the_in_process_adapter(cell, tmp_path):
    from reconvla_ur5.policy.pi0 import load_pi0
    from reconvla_ur5.policy.pi0_reduced import build_reduced_pi0, save_pi0_checkpoint

    folder = save_pi0_checkpoint(build_reduced_pi0(seed=1), tmp_path / "pi0")
    old = f'kind = "compact"\ncheckpoint = "{cell / "ckpt"}"'
    assert old in (cell / "sim.toml").read_text()
    text = (cell / "sim.toml").read_text().replace(old, f'kind = "pi0"\ncheckpoint = "{folder}"')
    (tmp_path / "pi0.toml").write_text(text)
    proc = PolicyServerProcess(tmp_path / "pi0.toml")  # starts while the adapter loads here
    try:
        adapter = load_pi0(folder, device="cpu")
        obs = observation(h=96, w=128)
        g_local = gen(11)
        local = adapter.sample(obs, 2, g_local)
        proc.wait_ready(120)
        with closing_client(proc.host, proc.port, latent_steps=2, timeout_s=60.0) as client:
            assert client.metadata.kind == "pi0" and client.metadata.checkpoint_sha256 == checkpoint_sha256(folder)
            assert client.chunk_size == adapter.chunk_size and client.latent_dim == adapter.latent_dim
            g_remote = gen(11)
            remote = client.sample(obs, 2, g_remote)
    finally:
        proc.stop()
    assert remote.actions.shape == (2, adapter.chunk_size, 7) and remote.latents.shape == (2, 2, adapter.latent_dim)
    assert_same_candidates(remote, local, latent_steps=2)
    assert g_remote.torch_state() == g_local.torch_state()  # the caller's generator advanced the same way


# ---------------------------------------------------------------------------- 3. kill -9 mid-episode
def test_kill_9_of_the_server_mid_episode_ends_it_cleanly(cell, tmp_path):
    """``run`` exits 4 (the loop could not act): the episode is over and recorded, its
    end_reason says the policy server was lost."""
    proc = PolicyServerProcess(cell / "sim.toml")  # starts alongside `run`, which retries its connection
    cfg = write_remote_toml(cell, tmp_path / "remote.toml", proc.port, connect_timeout_s=90.0, timeout_s=4.0)
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    run = subprocess.Popen([sys.executable, "-m", "reconvla_ur5.cli", "run", "--config", str(cfg), "--k", str(K),
                            "--no-smd-gate", "--max-steps", "200", "--quiet", "--out", str(out)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    folder = out / "episodes" / f"{TASK}-standard-cqr-s0"
    try:
        proc.wait_ready()
        deadline = time.monotonic() + 90
        while complete_lines(folder / "steps.jsonl") < 3:
            assert run.poll() is None, f"run ended before the kill: {run.communicate()}"
            assert time.monotonic() < deadline, "no steps within 90 s"
            time.sleep(0.01)
        proc.kill()
        killed_at = time.monotonic()
        stdout, stderr = run.communicate(timeout=60)
        ended_after = time.monotonic() - killed_at
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
        proc.stop()
    assert run.returncode == 4, stderr  # the loop could not act: jobs/run.py's exit codes
    assert ended_after < 60 and "Traceback" not in stderr, stderr
    episode = json.loads((folder / "episode.json").read_text())
    reason = episode["end_reason"]
    assert reason.startswith(f"policy_error: PolicyUnavailable: policy server {proc.uri} lost"), reason
    # the arm's ending was the normal one: servoStop() accepted, stopScript(), no watchdog
    assert "close failed" not in reason and "refused at close" not in reason and "watchdog" not in reason
    assert episode["protective_stop"] is False and 3 <= episode["steps"] < 200
    steps = steps_of(folder)
    assert steps[-1]["event"] == EVENT_FAULT and steps[-1]["detail"] == reason
    assert steps[-1]["action"] is None and steps[-1]["command"] is None  # nothing commanded after the loss
    assert all(s["action"] is not None for s in steps[:-1]) and len(steps) == episode["steps"] + 1
    summary = json.loads((out / "summary.json").read_text())
    assert [e["end_reason"] for e in summary["episodes"]] == [reason]
    assert "policy server" in stdout and "summary:" in stdout


# ---------------------------------------------------------------------------- 4. restarted server
@pytest.fixture(scope="module")
def spare_server(cell):
    """A server of the cell's policy for the tests that kill it (see :func:`spare`)."""
    with start_policy_server(cell / "sim.toml") as s:
        yield s


@pytest.fixture
def spare(spare_server):
    """The spare server, restarted first if a test before left it killed."""
    if spare_server.process.poll() is not None:
        spare_server.restart()
    return spare_server


def test_a_restarted_server_serves_the_next_episode(spare, compact):
    with closing_client(spare.host, spare.port, timeout_s=1.0, connect_timeout_s=1.5) as client:
        client.reset()
        assert_same_candidates(client.sample(observation(), K, gen(1)), compact.sample(observation(), K, gen(1)))
        spare.kill()
        # the next decision: the connection is seen closed (or lost mid-request), the reconnect
        # fails; the loop ends the episode
        with pytest.raises(PolicyUnavailable, match="lost|unreachable"):
            client.sample(observation(), K, gen(2))
        t0 = time.monotonic()
        with pytest.raises(PolicyUnavailable, match="unreachable"):  # still gone: reconnects for connect_timeout_s
            client.reset()
        assert time.monotonic() - t0 < 3.0
        spare.restart()
        client.reset()  # the next episode's start
        g_remote, g_local = gen(2), gen(2)
        assert_same_candidates(client.sample(observation(1), K, g_remote), compact.sample(observation(1), K, g_local))
        assert g_remote.torch_state() == g_local.torch_state()


def test_a_client_idle_across_a_restart_reconnects_at_reset(spare, compact):
    with closing_client(spare.host, spare.port, timeout_s=1.0) as client:
        client.sample(observation(), K, gen(1))
        spare.kill()
        spare.restart()  # between episodes: no decision saw the server go
        client.reset()
        assert_same_candidates(client.sample(observation(), K, gen(1)), compact.sample(observation(), K, gen(1)))


def test_a_server_gone_before_an_episode_ends_that_episode_with_a_reason(spare, twin, tmp_path):
    cfg, env, task, (cqr, smd, threshold) = twin
    with closing_client(spare.host, spare.port, timeout_s=0.5) as client:
        spare.kill()  # left killed: the spare fixture restarts it for a later test
        result = run_twin_episode(cfg, env, (client, cqr, smd, threshold), task, "standard", 0, tmp_path / "ep",
                                  max_steps=3)
    assert result.end_reason.startswith("policy_error: PolicyUnavailable") and result.steps == 0
    assert json.loads((tmp_path / "ep" / "episode.json").read_text())["end_reason"] == result.end_reason


# ---------------------------------------------------------------------------- 5. refusals
@pytest.mark.parametrize("token", ["wrong-token-123", None, ""], ids=["wrong", "missing", "empty"])
def test_a_token_server_on_loopback_refuses_a_wrong_or_missing_token(server, compact, token):
    t0 = time.monotonic()
    with pytest.raises(ValueError, match=r"refused: wrong or missing token") as err:
        RemotePolicy(server.host, server.port, token=token, connect_timeout_s=10.0)
    assert time.monotonic() - t0 < 2.0 and "\n" not in str(err.value)  # final: no retrying for the budget
    samples_fine(server, compact)


def test_a_non_ascii_token_is_refused_like_any_wrong_token(server, compact):
    with pytest.raises(ValueError, match=r"refused: wrong or missing token"):
        RemotePolicy(server.host, server.port, token="wröng-tökén", connect_timeout_s=1.0)


def test_load_policy_refuses_a_config_without_the_token(cell, server, compact):
    with pytest.raises(ValueError, match=r"refused: wrong or missing token") as err:
        load_policy(remote_cfg(cell, server.port, token=None))
    assert "\n" not in str(err.value)
    samples_fine(server, compact)


@pytest.mark.parametrize("change, match", [
    ({"loop": {"cameras": ("scene",)}}, r"it reads camera\(s\) \['wrist'\] that \[loop\] cameras \['scene'\] lacks"),
    ({"policy": {"sha256": "0" * 64}}, r"checkpoint sha256 [0-9a-f]{12}…, \[policy\] sha256 expects 000000000000…"),
], ids=["camera", "sha256"])
def test_load_policy_refuses_a_served_policy_that_does_not_fit(cell, server, compact, change, match):
    cfg = remote_cfg(cell, server.port, **change.get("policy", {}))
    if "loop" in change:
        cfg = cfg.replace("loop", **change["loop"])
    with pytest.raises(ValueError, match=match) as err:
        load_policy(cfg)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{cfg.source}: [policy] {server.uri}") and "does not fit" in msg
    samples_fine(server, compact)


def test_load_policy_accepts_the_right_sha256(cell, server):
    policy = load_policy(remote_cfg(cell, server.port, sha256=checkpoint_sha256(cell / "ckpt")))
    try:
        assert policy.metadata.checkpoint_sha256 == checkpoint_sha256(cell / "ckpt")
        assert policy.metadata.cameras == CAMERAS and policy.latent_dim == LATENT and policy.chunk_size == 4
    finally:
        policy.close()


def test_load_policy_names_an_unreachable_server(cell):
    from support.policy_server import free_port

    port = free_port()
    t0 = time.monotonic()
    with pytest.raises(ConnectionError, match=rf"\[policy\] policy server ws://127.0.0.1:{port} unreachable"):
        load_policy(remote_cfg(cell, port, connect_timeout_s=0.5))
    assert time.monotonic() - t0 < 3.0


def test_a_cqr_of_the_wrong_width_is_check_parts_error(cell, server, tmp_path, compact):
    from reconvla_ur5.reliability.cqr import CQR

    rng = np.random.default_rng(0)
    x = rng.normal(size=(80, 20)).astype(np.float32)
    CQR(max_epochs=1, hidden=(4,)).fit(x[:60], np.abs(x[:60, 0])).calibrate(x[60:], np.abs(x[60:, 0])).save(
        tmp_path / "cqr")
    cfg = remote_cfg(cell, server.port).replace("reliability", cqr=tmp_path / "cqr")
    with pytest.raises(ValueError, match=rf"cqr\.json: feature width 20 does not match the policy's latent width "
                                         rf"{LATENT} \+ 7 = {LATENT + 7}"):
        run_episodes(cfg, task_name=TASK, condition="standard", episodes=1, seed=0, out=tmp_path / "out", max_steps=2)
    assert not (tmp_path / "out").exists()
    samples_fine(server, compact)


def hello(ws):
    ws.send(wire.pack({"type": "hello", "protocol": wire.PROTOCOL, "token": TOKEN}))
    return wire.unpack(ws.recv(timeout=5))


def sample_message(**changes):
    obs = observation()
    msg = {"type": "sample", "id": 41, "k": 2, "latent_steps": 1,
           "observation": {"images": dict(obs.images), "state": obs.state, "instruction": obs.instruction,
                           "stamp_s": 0.0},
           "generator_state": torch.Generator().manual_seed(0).get_state().numpy().tobytes()}
    for key, value in changes.items():
        if key.startswith("obs."):
            msg["observation"][key[4:]] = value
        else:
            msg[key] = value
    return msg


def bad_array_sample():
    """A sample whose state array's 64 bytes claim a shape of 9 float64s."""
    return wire.pack(sample_message(**{"obs.state": {"__ndarray__": True, "dtype": "<f8", "shape": [9],
                                                     "data": bytes(64)}}))


@pytest.mark.parametrize("payload, reply_id, match", [
    ("a text frame", None, "expected a binary msgpack frame, got text"),
    (b"\x93\xc1 not msgpack", None, "not a msgpack message"),
    (wire.pack({"type": "frobnicate", "id": 5}), 5, "unknown message type 'frobnicate' \\(sample, reset\\)"),
    (msgpack.packb([1, 2]), None, "must be a map with a string 'type'"),
    (wire.pack(sample_message(generator_state=b"\x00" * 100)), 41,
     r"generator_state must be \d+ bytes, got 100"),
    (wire.pack(sample_message(generator_state=b"\xff" * len(torch.Generator().get_state().numpy().tobytes()))), 41,
     "generator_state is not a torch CPU generator state"),
    (wire.pack(sample_message(**{"obs.images": {"scene": observation().images["scene"]}})), 41,
     r"observation.images lacks camera\(s\) \['wrist'\]; the policy reads \['scene', 'wrist'\]"),
    (wire.pack(sample_message(**{"obs.state": np.zeros(6)})), 41, "observation.state must be 8 finite numbers"),
    (wire.pack(sample_message(k=0)), 41, r"k must be in 1..256, got 0"),
    (wire.pack(sample_message(latent_steps=5)), 41, r"latent_steps must be in 1..4, got 5"),
    (bad_array_sample(), None, r"array: 64 bytes do not hold a <f8 array of shape \[9\]"),
], ids=["text", "not-msgpack", "unknown-type", "not-a-map", "generator-size", "generator-bytes", "missing-camera",
        "state-size", "k", "latent-steps", "bad-array"])
def test_garbage_after_hello_gets_an_error_reply_and_the_server_serves_on(server, compact, payload, reply_id, match):
    from websockets.sync.client import connect

    with connect(server.uri, open_timeout=5) as ws:
        assert hello(ws)["type"] == "metadata"
        ws.send(payload)
        reply = wire.unpack(ws.recv(timeout=5))
        assert reply["type"] == "error" and reply["id"] == reply_id, reply
        assert re.search(match, reply["error"]) and "\n" not in reply["error"], reply["error"]
        ws.send(wire.pack({"type": "reset", "id": 6}))  # the same connection goes on
        assert wire.unpack(ws.recv(timeout=5)) == {"type": "ok", "id": 6}
        ws.send(wire.pack(sample_message(id=7)))
        good = wire.unpack(ws.recv(timeout=5))
        assert good["type"] == "candidates" and good["id"] == 7 and good["actions"].shape == (2, 4, 7)
    samples_fine(server, compact)


@pytest.mark.parametrize("first", ["a text frame", b"\xc1", wire.pack({"type": "sample", "id": 1}),
                                   wire.pack({"type": "hello", "protocol": 99, "token": TOKEN})],
                         ids=["text", "not-msgpack", "sample-first", "protocol"])
def test_garbage_instead_of_hello_is_refused_and_closed(server, compact, first):
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    with connect(server.uri, open_timeout=5) as ws:
        ws.send(first)
        reply = wire.unpack(ws.recv(timeout=5))
        assert reply["type"] == "error" and reply["error"].startswith("refused: ")
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=5)
        assert closed.value.rcvd.code == 1008
    samples_fine(server, compact)


@pytest.mark.parametrize("garbage", [b"\x00\x01\x02 hello policy\r\n\r\n", b"GET / HTTP/1.1\r\nHost: x\r\n\r\n",
                                     b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03" + bytes(40)],
                         ids=["binary", "plain-http", "tls-hello"])
def test_raw_bytes_on_the_port_get_a_closed_connection(server, compact, garbage):
    with socket.create_connection((server.host, server.port), timeout=5) as sock:
        sock.sendall(garbage)
        sock.shutdown(socket.SHUT_WR)
        received, deadline = b"", time.monotonic() + 10
        while time.monotonic() < deadline:
            chunk = sock.recv(4096)
            if not chunk:
                break
            received += chunk
        else:
            pytest.fail("the server kept the connection open")
    assert b"101 Switching Protocols" not in received
    assert received == b"" or received.startswith(b"HTTP/1.1 4"), received[:200]
    samples_fine(server, compact)


# ---------------------------------------------------------------------------- 6. faults in the server
class Scripted:
    """The cell's policy with a fault per call: ``fault(call)`` returns ``None``, ``"raise"``,
    ``"nan"`` (candidate 1 all NaN) or seconds to sleep first."""

    def __init__(self, inner, fault):
        self.inner, self.fault, self.calls = inner, fault, 0
        self.config, self.chunk_size, self.latent_dim = inner.config, inner.chunk_size, inner.latent_dim

    def reset(self):
        self.inner.reset()

    def sample(self, obs, k, generator):
        self.calls += 1
        fault = self.fault(self.calls)
        if fault == "raise":
            raise RuntimeError(f"scripted failure at call {self.calls}")
        if isinstance(fault, float):
            time.sleep(fault)
        c = self.inner.sample(obs, k, generator)
        if fault == "nan":
            actions, latents = c.actions.copy(), c.latents.copy()
            actions[1], latents[1] = np.nan, np.nan
            c = replace(c, actions=actions, latents=latents)
        return c


@contextlib.contextmanager
def serving(policy, cell):
    srv = PolicyServer(policy, policy_metadata(policy, "compact", cell / "ckpt"), "127.0.0.1", 0).start()
    try:
        yield srv
    finally:
        srv.stop()


def test_a_policy_that_raises_fails_that_decision_only(cell, compact):
    policy = Scripted(compact, lambda call: "raise" if call == 1 else None)
    with serving(policy, cell) as srv, closing_client("127.0.0.1", srv.port) as client:
        g = gen(1)
        before = g.torch_state()
        with pytest.raises(RemotePolicyError, match="policy raised RuntimeError: scripted failure at call 1"):
            client.sample(observation(), K, g)
        assert g.torch_state() == before
        assert_same_candidates(client.sample(observation(), K, g), compact.sample(observation(), K, gen(1)))
    assert policy.calls == 2


def test_nan_candidates_come_back_as_nan(cell, compact):
    with serving(Scripted(compact, lambda call: "nan"), cell) as srv, closing_client("127.0.0.1", srv.port) as client:
        remote = client.sample(observation(), K, gen(3))
    local = compact.sample(observation(), K, gen(3))
    assert np.isnan(remote.actions[1]).all() and np.isnan(remote.latents[1]).all()
    np.testing.assert_array_equal(remote.actions[[0, 2]], local.actions[[0, 2]])
    np.testing.assert_array_equal(remote.latents[[0, 2]], local.latents[[0, 2], :1])


def test_a_late_reply_is_a_timeout_and_never_answers_the_next_call(cell, compact):
    policy = Scripted(compact, lambda call: 0.8 if call == 1 else None)
    with serving(policy, cell) as srv, closing_client("127.0.0.1", srv.port, timeout_s=0.4) as client:
        g = gen(1)
        before = g.torch_state()
        t0 = time.monotonic()
        with pytest.raises(PolicyTimeout, match=r"no reply within 0.400 s"):
            client.sample(observation(), K, g)
        assert 0.35 < time.monotonic() - t0 < 0.75
        assert g.torch_state() == before  # the caller's noise was not consumed
        time.sleep(0.6)  # the late reply (seed 1, observation 0) has arrived by now
        remote = client.sample(observation(1), K, gen(2))
    assert_same_candidates(remote, compact.sample(observation(1), K, gen(2)))
    assert policy.calls == 2


@pytest.fixture(scope="module")
def twin(cell):
    from reconvla_ur5.envs.task_env import TaskEnv
    from reconvla_ur5.envs.tasks import load_task

    cfg = local_cfg(cell)
    env = TaskEnv(cfg)
    try:
        yield cfg, env, load_task(TASK), load_reliability(cfg)
    finally:
        env.close()


def test_the_loop_holds_on_a_late_decision_and_goes_on(cell, compact, twin, tmp_path):
    cfg, env, task, (cqr, smd, threshold) = twin
    policy = Scripted(compact, lambda call: 0.85 if call == 2 else None)
    with serving(policy, cell) as srv, closing_client("127.0.0.1", srv.port, timeout_s=0.6) as client:
        result = run_twin_episode(cfg, env, (client, cqr, smd, threshold), task, "standard", 0, tmp_path / "ep",
                                  max_steps=6)
    steps = steps_of(tmp_path / "ep")
    assert [s["event"] for s in steps] == [None, EVENT_POLICY_TIMEOUT, None, None, None, None]
    assert steps[1]["action"] is None and "no reply within 0.600 s" in steps[1]["detail"]
    assert all(s["action"] is not None for i, s in enumerate(steps) if i != 1)
    assert result.steps == 6 and result.holds == 1 and result.end_reason.startswith("max_steps")
    assert policy.calls == 6  # the late decision's reply was dropped, every step asked once


def test_nan_candidates_through_the_loop_are_never_chosen(cell, compact, twin, tmp_path):
    cfg, env, task, (cqr, smd, threshold) = twin
    local_policy = Scripted(compact, lambda call: "nan")
    run_twin_episode(cfg, env, (local_policy, cqr, smd, threshold), task, "standard", 0, tmp_path / "local",
                     max_steps=4)
    with serving(Scripted(compact, lambda call: "nan"), cell) as srv, closing_client("127.0.0.1", srv.port) as client:
        run_twin_episode(cfg, env, (client, cqr, smd, threshold), task, "standard", 0, tmp_path / "remote",
                         max_steps=4)
    remote, local = steps_of(tmp_path / "remote"), steps_of(tmp_path / "local")
    assert all(s["cqr_bounds"][1] is None and s["chosen_index"] in (0, 2) and s["action"] for s in remote)
    assert [s["action"] for s in remote] == [s["action"] for s in local]
    assert [s["cqr_bounds"] for s in remote] == [s["cqr_bounds"] for s in local]


# ---------------------------------------------------------------------------- 7. serve-policy refuses
@pytest.mark.parametrize("argv, match", [
    (["--host", "192.0.2.1"], r"policy server host '192\.0\.2\.1': binding a non-loopback address .*--token"),
    (["--host", "0.0.0.0"], r"policy server host '0\.0\.0\.0': binding a non-loopback address"),
    (["--token", "short"], r"policy server token: expected at least 8 characters"),
    (["--port", "70000"], r"--port: expected 0\.\.65535, got 70000"),
], ids=["test-net", "any", "short-token", "port"])
def test_serve_policy_refuses_a_bad_bind_with_one_line_and_binds_nothing(cell, monkeypatch, capsys, argv, match):
    bound = []
    real_bind = socket.socket.bind
    monkeypatch.setattr(socket.socket, "bind", lambda self, addr: bound.append(addr) or real_bind(self, addr))
    monkeypatch.setattr(PolicyServer, "__init__", lambda *a, **k: pytest.fail("a server was constructed"))
    assert cli.main(["serve-policy", "--config", str(cell / "sim.toml"), *argv]) == 2
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1 and captured.err.startswith("reconvla-ur5 serve-policy: ")
    assert re.search(match, captured.err), captured.err
    assert bound == [] and "ready" not in captured.out


def test_serve_policy_refuses_to_serve_a_remote_config(cell, tmp_path, capsys):
    cfg = write_remote_toml(cell, tmp_path / "remote.toml", 8765)
    assert cli.main(["serve-policy", "--config", str(cfg), "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and 'kind = "remote"' in err


# ---------------------------------------------------------------------------- 8. config validation
@pytest.mark.parametrize("line, key", [
    ("port = 0", "port"), ("port = 70000", "port"), ("port = -1", "port"), ('port = "8765"', "port"),
    ("timeout_s = 0", "timeout_s"), ("timeout_s = inf", "timeout_s"), ("timeout_s = nan", "timeout_s"),
    ("timeout_s = -2.0", "timeout_s"), ("connect_timeout_s = 0", "connect_timeout_s"),
    ("connect_timeout_s = inf", "connect_timeout_s"), ("latent_steps = 0", "latent_steps"),
    ("latent_steps = 1.5", "latent_steps"), ("hostname = \"x\"", "unknown key"),
    ("port = true", "port"), ("timeout_s = 5.0", "timeout_s"),  # not below [loop] decision_timeout_s = 5
])
def test_bad_remote_policy_fields_are_one_line_errors_naming_the_key(tmp_path, line, key):
    path = tmp_path / "cell.toml"
    path.write_text(f'[policy]\nkind = "remote"\nhost = "127.0.0.1"\n{line}\n')
    with pytest.raises(ValueError) as err:
        load_config(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: [policy] {key}") and "\n" not in msg, msg


def test_good_remote_policy_fields_load(tmp_path):
    path = tmp_path / "cell.toml"
    path.write_text('[policy]\nkind = "remote"\nhost = "10.0.0.5"\nport = 65535\ntoken = "abcdefgh"\n'
                    'timeout_s = 0.25\nconnect_timeout_s = 3\nlatent_steps = 2\nsha256 = "ab"\n')
    p = load_config(path).policy
    assert (p.host, p.port, p.token, p.timeout_s, p.connect_timeout_s, p.latent_steps, p.sha256) == (
        "10.0.0.5", 65535, "abcdefgh", 0.25, 3, 2, "ab")


def test_latent_steps_beyond_the_served_chunk_is_refused_by_the_client(cell, server):
    with pytest.raises(ValueError, match=r"latent_steps: expected 1..4 \(the served chunk\), got 5"):
        load_policy(remote_cfg(cell, server.port, latent_steps=5))
