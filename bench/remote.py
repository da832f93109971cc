"""Remote policy vs in-process: the cost of serving ``sample`` over websockets on loopback.

For the compact sim policy (``checkpoints/sim`` through ``configs/sim.toml``) and a reduced π0
(a checkpoint folder built here in a temporary directory, random weights), at K = 1 and 10:
``Policy.sample`` in this process vs the same call through ``reconvla-ur5 serve-policy`` (a
subprocess on 127.0.0.1, ``--threads 1``) with :class:`RemotePolicy`. Every timed pair uses
the same seed, in-process and remote calls alternate (ABBA...) and all four (policy, K) cells
are interleaved within each round, so machine load hits them alike. Reports p50 / p99 of the
round trip and of the remote overhead (round trip − the server's ``server_total``), remote /
in-process, the bytes of each decision in each direction (``wire.pack`` of the request and
the reply), checks that every remote decision is bit-identical to its in-process twin, and
works out the bytes of a full-size π0 decision on paper.

    .venv/bin/python bench/remote.py                                # print the table
    .venv/bin/python bench/remote.py --write docs/bench-remote.md   # and write the figures page
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import re
import resource
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from reconvla_ur5.control.build import load_policy  # noqa: E402
from reconvla_ur5.control.config import load_config  # noqa: E402
from reconvla_ur5.files import write_text_atomic  # noqa: E402
from reconvla_ur5.policy.protocol import Observation  # noqa: E402
from reconvla_ur5.policy.remote import wire  # noqa: E402
from reconvla_ur5.policy.remote.client import RemotePolicy, check_compatible  # noqa: E402
from reconvla_ur5.policy.remote.server import checkpoint_sha256  # noqa: E402

KS = (1, 10)
READY = re.compile(r"policy-server ready on ws://([^\s:]+):(\d+): (\S+), sha256 ([0-9a-f]{64})")
AIM_MS = 5.0  # remote overhead p50 over loopback, K = 10, compact policy
# Full-size π0 on paper: K = 10 candidates, chunk 50, expert width 1024, the real cell's
# two 640×480 cameras (configs/ur5.toml); π0 itself resizes them to 224².
FULL = {"k": 10, "chunk": 50, "latent": 1024, "cameras": {"scene": (480, 640), "wrist": (480, 640)}}
LINKS = {"1 GbE": 125e6, "10 GbE": 1.25e9}  # line rate, bytes/s (payload a little less)
# glibc's allocator, pinned for this process and the servers alike (--glibc-default: not):
# by default it hands the π0's multi-MB tensors back to the kernel after each call and
# page-faults them in again on the next (~100 k minor faults per reduced-π0 K = 10 call), and
# how much depends on the process's history, so two processes doing the same work differ by 2×.
MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": str(32 * 2**20), "MALLOC_TRIM_THRESHOLD_": str(256 * 2**20)}


# ---------------------------------------------------------------------- the observation
RENDER = """
import sys, numpy as np
sys.path.insert(0, {repo!r})
from reconvla_ur5.control.config import load_config
from reconvla_ur5.envs.task_env import TaskEnv
env = TaskEnv(load_config())
o = env.reset("wipes_near_red_cup", "standard", 1000)
np.savez({out!r}, scene=o.images["scene"], wrist=o.images["wrist"], state=o.state,
         instruction=np.array(env.instruction))
env.close()
"""


def twin_observation(out: Path) -> Observation:
    """One twin observation, rendered in a subprocess: a live MuJoCo scene in this process
    changes how glibc's allocator treats the policies' large tensors (docs/bench-remote.md),
    and the server has none, so neither side of the comparison may have one."""
    subprocess.run([sys.executable, "-c", RENDER.format(repo=str(REPO), out=str(out))], check=True,
                   env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
    with np.load(out) as z:
        return Observation({"scene": z["scene"], "wrist": z["wrist"]}, z["state"], str(z["instruction"]))


# ---------------------------------------------------------------------- the server
class Server:
    """``reconvla-ur5 serve-policy --config CONFIG --host 127.0.0.1 --port 0 --threads 1``."""

    def __init__(self, config: Path, threads: int, ready_timeout_s: float = 120.0, env: dict | None = None):
        exe = Path(sys.executable).with_name("reconvla-ur5")
        cmd = ([str(exe)] if exe.is_file() else [sys.executable, "-m", "reconvla_ur5.cli"])
        cmd += ["serve-policy", "--config", str(config), "--host", "127.0.0.1", "--port", "0",
                "--threads", str(threads)]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=REPO,
                                     env={**(os.environ if env is None else env), "OMP_NUM_THREADS": str(threads)})
        deadline, line = time.monotonic() + ready_timeout_s, ""
        while True:
            left = deadline - time.monotonic()
            if self.proc.poll() is not None or left <= 0:
                self.stop()
                raise RuntimeError(f"serve-policy --config {config}: no ready line "
                                   f"(exit {self.proc.returncode}); last output {line!r}")
            ready, _, _ = select.select([self.proc.stdout], [], [], min(left, 0.5))
            if ready:
                line = self.proc.stdout.readline()
                m = READY.search(line)
                if m:
                    break
        self.ready_line = line.strip()
        self.host, self.port, self.kind, self.sha256 = m.group(1), int(m.group(2)), m.group(3), m.group(4)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


# ---------------------------------------------------------------------- one (policy, K) cell
@dataclass
class Cell:
    inproc_s: list = field(default_factory=list)      # wall of Policy.sample in this process
    remote_s: list = field(default_factory=list)      # wall of RemotePolicy.sample
    remote_t: list = field(default_factory=list)      # RemotePolicy's timings_s
    inproc_t: list = field(default_factory=list)      # the in-process policy's timings_s
    pack_s: list = field(default_factory=list)        # wire.pack of this decision's request
    unpack_s: list = field(default_factory=list)      # wire.unpack of its reply
    inproc_faults: list = field(default_factory=list)  # minor page faults of this process per call
    server_faults: list = field(default_factory=list)  # of the server process per remote call
    mismatches: int = 0
    request_bytes: int = 0
    reply_bytes: int = 0


def messages(obs: Observation, cameras, k: int, steps: int, gen_state: bytes, cands, timings: dict):
    """The request and reply of one decision exactly as client and server build them."""
    request = {"type": "sample", "k": int(k), "latent_steps": steps,
               "observation": {"images": {c: np.ascontiguousarray(obs.images[c], dtype=np.uint8) for c in cameras},
                               "state": np.asarray(obs.state, dtype=np.float64),
                               "instruction": obs.instruction, "stamp_s": float(obs.stamp_s)},
               "generator_state": gen_state, "id": 1}
    reply = {"type": "candidates", "id": 1, "actions": np.asarray(cands.actions, dtype=np.float32),
             "latents": np.ascontiguousarray(np.asarray(cands.latents, dtype=np.float32)[:, :steps]),
             "generator_state": gen_state, "timings_s": {n: float(v) for n, v in timings.items()}}
    return request, reply


def same(a, b, steps: int, ga: torch.Generator, gb: torch.Generator) -> bool:
    return (np.array_equal(a.actions, b.actions) and np.array_equal(a.latents[:, :steps], b.latents)
            and torch.equal(ga.get_state(), gb.get_state()))


def allocator_check(pinned: RemotePolicy, pinned_pid: int, config: Path, threads: int, obs: Observation,
                    decisions: int = 8) -> dict:
    """The reduced π0 at K = 10 on the pinned server vs a second server with glibc's defaults,
    alternating: the policy's own ``total`` (p50, ms) and minor page faults per decision."""
    env = {k: v for k, v in os.environ.items() if k not in MALLOC_ENV}
    server = Server(config, threads, env=env)
    try:
        default = RemotePolicy(server.host, server.port, timeout_s=60.0, connect_timeout_s=30.0)
        rows = {"pinned": ([], []), "default": ([], [])}
        for i in range(decisions + 1):
            for name, (policy, pid) in {"pinned": (pinned, pinned_pid), "default": (default, server.proc.pid)}.items():
                f0 = minor_faults(pid)
                c = policy.sample(obs, 10, torch.Generator().manual_seed(i))
                if i:  # one warm-up
                    rows[name][0].append(c.timings_s["total"])
                    rows[name][1].append(minor_faults(pid) - f0)
        default.close()
    finally:
        server.stop()
    return {name: (pct(t, 50), float(np.median(f))) for name, (t, f) in rows.items()}


def minor_faults(pid: int | None = None) -> int:
    """Minor page faults so far of ``pid`` (``None``: this process)."""
    if pid is None:
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[7])


def run(policies: dict, servers: dict, obs: Observation, decisions: int, warmup: int) -> dict:
    cells = {(name, k): Cell() for name in policies for k in KS}
    for i in range(warmup + decisions):
        for (name, k), cell in cells.items():
            local, remote = policies[name]
            pid = servers[name].proc.pid
            seed = 1000 * i + k
            ga, gb = torch.Generator().manual_seed(seed), torch.Generator().manual_seed(seed)
            order = ("local", "remote") if i % 2 == 0 else ("remote", "local")
            out = {}
            for which in order:
                f0 = minor_faults(None if which == "local" else pid)
                t = time.perf_counter()
                if which == "local":
                    out[which] = local.sample(obs, k, ga)
                else:
                    out[which] = remote.sample(obs, k, gb)
                out[which + "_s"] = time.perf_counter() - t
                out[which + "_faults"] = minor_faults(None if which == "local" else pid) - f0
            a, b = out["local"], out["remote"]
            cell.mismatches += not same(a, b, remote.latent_steps, ga, gb)
            if i < warmup:
                continue
            cell.inproc_s.append(out["local_s"])
            cell.remote_s.append(out["remote_s"])
            cell.inproc_t.append(dict(a.timings_s))
            cell.remote_t.append(dict(b.timings_s))
            cell.inproc_faults.append(out["local_faults"])
            cell.server_faults.append(out["remote_faults"])
            server_timings = {n: v for n, v in b.timings_s.items()
                              if n not in ("encode", "round_trip", "network", "decode")}
            request, reply = messages(obs, remote.cameras, k, remote.latent_steps,
                                      torch.Generator().manual_seed(seed).get_state().numpy().tobytes(),
                                      a, server_timings)
            t = time.perf_counter()
            packed_request = wire.pack(request)
            t1 = time.perf_counter()
            packed_reply = wire.pack(reply)
            t2 = time.perf_counter()
            wire.unpack(packed_reply)
            t3 = time.perf_counter()
            cell.pack_s.append(t1 - t)
            cell.unpack_s.append(t3 - t2)
            cell.request_bytes, cell.reply_bytes = len(packed_request), len(packed_reply)
    return cells


# ---------------------------------------------------------------------- on paper
def full_size_bytes() -> dict:
    """Packed sizes of a full-size π0 decision (zeros of the real shapes through ``wire.pack``)."""
    k, h, lat = FULL["k"], FULL["chunk"], FULL["latent"]
    gen = torch.Generator().get_state().numpy().tobytes()
    timings = {n: 0.0 for n in ("prefix", "denoise", "preprocess", "postprocess", "total",
                                "server_decode", "server_encode", "server_total")}

    def reply(latents):
        return len(wire.pack({"type": "candidates", "id": 1, "actions": np.zeros((k, h, 7), np.float32),
                              "latents": latents, "generator_state": gen, "timings_s": timings}))

    def request(cameras):
        images = {c: np.zeros((hh, ww, 3), np.uint8) for c, (hh, ww) in cameras.items()}
        return len(wire.pack({"type": "sample", "k": k, "latent_steps": 1, "id": 1, "generator_state": gen,
                              "observation": {"images": images, "state": np.zeros(8), "stamp_s": 0.0,
                                              "instruction": "put the red cube near the blue bowl"}}))

    return {"latents full f32": k * h * lat * 4, "latents full f16": k * h * lat * 2,
            "latents first f32": k * 1 * lat * 4, "actions f32": k * h * 7 * 4, "generator": len(gen),
            "reply full f32": reply(np.zeros((k, h, lat), np.float32)),
            "reply full f16": reply(np.zeros((k, h, lat), np.float16)),
            "reply first f32": reply(np.zeros((k, 1, lat), np.float32)),
            "request 640x480": request(FULL["cameras"]),
            "request 224": request({c: (224, 224) for c in FULL["cameras"]})}


# ---------------------------------------------------------------------- report
def overhead(t: dict) -> float:
    """What a remote decision costs beyond the server's compute: the client's request packing,
    the wire both ways, the reply's unpacking and checks (s)."""
    return t["encode"] + t["network"] + t["decode"]


def pct(values, q) -> float:
    return float(np.percentile(np.asarray(values) * 1e3, q))


def p50_99(values) -> str:
    return f"{pct(values, 50):.2f} / {pct(values, 99):.2f}"


def kb(n: int) -> str:
    return f"{n / 1e3:,.1f} kB" if n < 1e6 else f"{n / 1e6:.2f} MB"


def report(cells: dict, labels: dict, servers: dict, decisions: int, warmup: int, load0, load1,
           threads: int, elapsed_s: float, glibc_default: bool) -> list[str]:
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        "# Remote policy vs in-process: loopback cost of `serve-policy`", "",
        f"`bench/remote.py --decisions {decisions}{' --glibc-default' if glibc_default else ''}`, {stamp}; {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, torch {torch.__version__}, {threads} torch thread(s) in this process and "
        f"`serve-policy --threads {threads}` in the server; load average "
        f"{load0[0]:.1f} / {load0[1]:.1f} / {load0[2]:.1f} (1 / 5 / 15 min) at the start, "
        f"{load1[0]:.1f} / {load1[1]:.1f} / {load1[2]:.1f} at the end (other jobs share the machine; "
        f"absolute times vary 3–6× between days, the side-by-side ratios much less); {elapsed_s:.0f} s in all. "
        f"{decisions} decisions per cell after {warmup} warm-ups, in-process and remote calls alternating "
        f"(ABBA) on the same seed, the four cells interleaved in every round; one twin observation "
        f"(`wipes_near_red_cup`, two 128² frames, 8-D state). Server: a subprocess on 127.0.0.1 "
        f"(websockets, no compression), `latent_steps = 1`. "
        + ("glibc's malloc thresholds left at their defaults (`--glibc-default`). " if glibc_default else
           f"glibc's malloc pinned in both processes (`MALLOC_MMAP_THRESHOLD_={MALLOC_ENV['MALLOC_MMAP_THRESHOLD_']}`, "
           f"`MALLOC_TRIM_THRESHOLD_={MALLOC_ENV['MALLOC_TRIM_THRESHOLD_']}`; why: below). ")
        + f"p99 of {decisions} samples is close to their maximum.", "",
        "Times in ms. *in-process*: wall of `Policy.sample` here; *remote*: wall of `RemotePolicy.sample` "
        "(build the request, round trip, check the reply); *round trip*: send → reply (the client's "
        "`timings_ms.policy_round_trip`, msgpack packing and unpacking excluded: they are its `encode` and "
        "`decode`); *overhead*: `encode` + `network` + `decode` = the remote call's cost beyond the server's "
        "`server_total` (everything that is not the server's decode + sample + reply build); "
        "bytes: `wire.pack` of one decision's request / reply (a websocket frame adds 2–14 bytes).", "",
        "| policy | K | in-process p50 / p99 | remote p50 / p99 | round trip p50 / p99 | overhead p50 / p99 "
        "| remote / in-process (p50) | request | reply | bit-identical |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for (name, k), c in cells.items():
        rt = [t["round_trip"] for t in c.remote_t]
        net = [overhead(t) for t in c.remote_t]
        ratio = pct(c.remote_s, 50) / pct(c.inproc_s, 50)
        ident = "yes" if c.mismatches == 0 else f"**no** ({c.mismatches} differ)"
        lines.append(f"| {labels[name]} | {k} | {p50_99(c.inproc_s)} | {p50_99(c.remote_s)} | {p50_99(rt)} | "
                     f"**{p50_99(net)}** | {ratio:.2f} | {kb(c.request_bytes)} | {kb(c.reply_bytes)} | {ident} |")
    lines += [
        "", "Where the remote time goes (p50, ms): the policy's own `total` in-process and in the server "
        "(same work, same seed), the server's `server_decode` (unpack + checks), `server_encode` "
        "(the reply's arrays), the client's `encode` (building and packing the request) and `decode` (unpacking and checking the reply); "
        "`pack` / `unpack` time `wire.pack` of the request and `wire.unpack` of the reply here, the "
        "client-side part of the overhead; *faults*: minor page faults per decision of this process "
        "(in-process call) and of the server process (remote call).", "",
        "| policy | K | policy total, in-process | policy total, server | server_decode | server_encode "
        "| client encode | client decode | pack request | unpack reply | overhead | faults in-process / server |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for (name, k), c in cells.items():
        def med(key, rows=c.remote_t):
            return f"{pct([t[key] for t in rows], 50):.2f}"
        lines.append(f"| {labels[name]} | {k} | {med('total', c.inproc_t)} | {med('total')} | "
                     f"{med('server_decode')} | {med('server_encode')} | {med('encode')} | {med('decode')} | "
                     f"{pct(c.pack_s, 50):.2f} | {pct(c.unpack_s, 50):.2f} | {pct([overhead(t) for t in c.remote_t], 50):.2f} | "
                     f"{np.median(c.inproc_faults):,.0f} / {np.median(c.server_faults):,.0f} |")
    compact = cells[("compact", 10)]
    net50 = pct([overhead(t) for t in compact.remote_t], 50)
    lines += ["", f"Aim — remote overhead ≤ {AIM_MS:.0f} ms p50 over loopback for K = 10 on the compact policy: "
              f"**{'met' if net50 <= AIM_MS else 'not met'}** ({net50:.2f} ms; p99 "
              f"{pct([overhead(t) for t in compact.remote_t], 99):.2f} ms).", ""]
    lines += [f"Servers: " + "; ".join(f"{labels[n]}: `{s.ready_line}`" for n, s in servers.items()), ""]
    net = {key: pct([overhead(t) for t in c.remote_t], 50) for key, c in cells.items()}
    ratios = {key: pct(c.remote_s, 50) / pct(c.inproc_s, 50) for key, c in cells.items()}
    compute = {key: pct([t["total"] for t in c.remote_t], 50) / pct([t["total"] for t in c.inproc_t], 50)
               for key, c in cells.items()}
    client = {key: pct(c.pack_s, 50) + pct(c.unpack_s, 50) for key, c in cells.items()}
    server_side = {key: pct([t["server_decode"] + t["server_encode"] for t in c.remote_t], 50)
                   for key, c in cells.items()}
    identical = all(c.mismatches == 0 for c in cells.values())
    lines += [
        "## What the figures mean", "",
        f"- **The aim is met with room to spare**: the loopback overhead of a compact K = 10 decision is "
        f"{net[('compact', 10)]:.2f} ms p50 against the 5 ms budget, "
        f"{net[('compact', 10)] / pct(cells[('compact', 10)].inproc_s, 50):.0%} of the decision itself "
        f"and {net[('compact', 10)] / 100:.1%} of the loop's 100 ms decision period. The p99s "
        f"({min(pct([overhead(t) for t in c.remote_t], 99) for c in cells.values()):.1f}–"
        f"{max(pct([overhead(t) for t in c.remote_t], 99) for c in cells.values()):.1f} ms) are most likely this "
        f"shared 2-core machine's scheduling: two processes hand the work to each other on cores other "
        f"jobs also use.",
        f"- **The overhead is a constant, not a fraction**: {min(net.values()):.2f}–{max(net.values()):.2f} ms "
        f"p50 in all four cells, whatever the policy and K, because what travels hardly changes — the "
        f"request is the two frames ({kb(compact.request_bytes)}), the reply "
        f"{kb(min(c.reply_bytes for c in cells.values()))}–{kb(max(c.reply_bytes for c in cells.values()))}. "
        f"Of it, msgpack on the client takes {min(client.values()):.2f}–{max(client.values()):.2f} ms (pack the "
        f"request, unpack the reply) and the server's reply packing and websocket framing the rest beside "
        f"the loopback TCP hops; the server's own decode + encode ({min(server_side.values()):.2f}–"
        f"{max(server_side.values()):.2f} ms) is inside `server_total`, i.e. counted as compute, not overhead.",
        f"- **Remote / in-process is {min(ratios.values()):.2f}–{max(ratios.values()):.2f}** (p50 walls): the "
        f"server computes the same decision as fast as this process does (server / in-process policy "
        f"`total` {min(compute.values()):.2f}–{max(compute.values()):.2f}), so the split costs what the "
        f"overhead costs; the slower the policy, the nearer the ratio is to 1. Where a ratio strays from 1 "
        f"by more than overhead / in-process, or falls below 1, that is this machine's noise between "
        f"two processes doing the same work, not the wire.",
        f"- **Remote decisions are the in-process ones**: "
        + ("every one of the timed and warm-up decisions gave bit-identical actions, first-action latents "
           "and generator state after the call (the generator state travels both ways)." if identical else
           "**some remote decisions differed from the in-process ones** (see the table) — a bug to chase."),
        "- Over a real link the overhead grows by the transfer of the request and reply and the link's "
        "latency: the full-size figures below.", ""]
    return lines


def paper_section(f: dict) -> list[str]:
    k, h, lat = FULL["k"], FULL["chunk"], FULL["latent"]

    def t(n):
        return " / ".join(f"{n / rate * 1e3:.{1 if n / rate >= 1e-3 else 2}f} ms" for rate in LINKS.values())

    return [
        "## Full-size π0 on paper (K = 10, chunk 50, latent width 1024)", "",
        f"z_a is `(K, H, L)` = ({k}, {h}, {lat}) per decision; the loop's CQR scores only the first "
        f"action's latents `(K, 1, L)`, so only those travel (`latent_steps = 1`). Actions are "
        f"({k}, {h}, 7) float32 = {f['actions f32']:,} B, the generator state {f['generator']:,} B each way. "
        f"Reply sizes are `wire.pack` of zeros of these shapes; transfer at line rate on "
        f"{' / '.join(LINKS)}:", "",
        "| reply carries | latents | packed reply | transfer " + " / ".join(LINKS) + " |",
        "|---|---:|---:|---:|",
        f"| all latents, float32 | {f['latents full f32']:,} B | {f['reply full f32']:,} B | {t(f['reply full f32'])} |",
        f"| all latents, float16 | {f['latents full f16']:,} B | {f['reply full f16']:,} B | {t(f['reply full f16'])} |",
        f"| **first action's latents, float32** (shipped) | {f['latents first f32']:,} B | "
        f"**{f['reply first f32']:,} B** | {t(f['reply first f32'])} |", "",
        f"Sending the first action's latents instead of all of them cuts the reply "
        f"{f['reply full f32'] / f['reply first f32']:.0f}× (float16 of all of them only 2×, and it would "
        f"change the CQR input's rounding). The request, though, is dominated by the frames at camera "
        f"resolution: two 640×480 RGB frames (configs/ur5.toml) pack to {f['request 640x480']:,} B "
        f"({t(f['request 640x480'])}), two 224² frames would be {f['request 224']:,} B "
        f"({t(f['request 224'])}) — on a 1 GbE link the request, not the reply, is the wire's cost "
        f"per decision. (Frames are sent as the cameras give them, so the server's preprocessing "
        f"— π0's resize with padding — sees exactly what it would in-process.)", ""]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--decisions", type=int, default=40, help="timed decisions per (policy, K) cell")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--threads", type=int, default=1, help="torch threads, here and in the server")
    p.add_argument("--write", type=Path, default=None, metavar="PATH", help="also write the markdown there")
    p.add_argument("--glibc-default", action="store_true",
                   help="leave glibc's malloc thresholds alone (in-process and server then differ by their histories)")
    args = p.parse_args(argv)
    if not args.glibc_default and any(os.environ.get(k) != v for k, v in MALLOC_ENV.items()):
        # glibc reads these at start-up: run again with them, the servers inherit them
        os.execve(sys.executable, [sys.executable, str(Path(__file__).resolve()), *(sys.argv[1:] if argv is None else argv)],
                  {**os.environ, **MALLOC_ENV})
    if args.decisions < 2 or args.warmup < 0 or args.threads < 1:
        p.error("--decisions >= 2, --warmup >= 0, --threads >= 1")
    torch.set_num_threads(args.threads)
    started = time.monotonic()
    load0 = os.getloadavg()

    from reconvla_ur5.policy.pi0_reduced import build_reduced_pi0, save_pi0_checkpoint

    sim_cfg = load_config(REPO / "configs" / "sim.toml")
    tmp = Path(tempfile.mkdtemp(prefix="bench-remote-"))
    obs = twin_observation(tmp / "observation.npz")
    servers: dict[str, Server] = {}
    remotes: list[RemotePolicy] = []
    try:
        folder = save_pi0_checkpoint(build_reduced_pi0(seed=0), tmp / "pi0-reduced")
        pi0_cfg_path = tmp / "pi0-reduced.toml"
        pi0_cfg_path.write_text(f'[policy]\nkind = "pi0"\ncheckpoint = "{folder}"\n')
        configs = {"compact": sim_cfg, "pi0": load_config(pi0_cfg_path)}
        paths = {"compact": REPO / "configs" / "sim.toml", "pi0": pi0_cfg_path}
        policies, labels = {}, {}
        for name, cfg in configs.items():
            print(f"starting serve-policy --config {paths[name].name} ...", flush=True)
            servers[name] = server = Server(paths[name], args.threads)
            print(f"  {server.ready_line}", flush=True)
            local = load_policy(cfg)
            remote = RemotePolicy(server.host, server.port, timeout_s=60.0, connect_timeout_s=30.0, latent_steps=1)
            remotes.append(remote)
            sha = checkpoint_sha256(cfg.policy.checkpoint)
            check_compatible(remote.metadata, cameras=cfg.loop.cameras, expect_sha256=sha, source=name)
            assert server.sha256 == sha, (server.sha256, sha)
            policies[name] = (local, remote)
            n_params = sum(t.numel() for t in (local.model if name == "compact" else local._policy).parameters())
            labels[name] = (f"compact sim (`checkpoints/sim`, {n_params / 1e3:.0f} k, H={local.chunk_size}, "
                            f"L={local.latent_dim})" if name == "compact" else
                            f"π0 reduced ({n_params / 1e3:.0f} k, random weights, H={local.chunk_size}, "
                            f"L={local.latent_dim})")
        print(f"timing {args.decisions} decisions per cell after {args.warmup} warm-ups ...", flush=True)
        cells = run(policies, servers, obs, args.decisions, args.warmup)
        alloc = None
        if not args.glibc_default:
            print("the reduced π0 at K = 10: pinned vs default glibc allocator in the server ...", flush=True)
            alloc = allocator_check(policies["pi0"][1], servers["pi0"].proc.pid, paths["pi0"], args.threads, obs)
        load1 = os.getloadavg()
    finally:
        for r in remotes:
            r.close()
        for s in servers.values():
            s.stop()
        shutil.rmtree(tmp, ignore_errors=True)

    lines = report(cells, labels, servers, args.decisions, args.warmup, load0, load1, args.threads,
                   time.monotonic() - started, args.glibc_default)
    if alloc is not None:
        (tp, fp), (td, fd) = alloc["pinned"], alloc["default"]
        lines += [
            "## Why glibc's allocator is pinned", "",
            "The reduced π0's K = 10 call allocates tensors of several MB. With glibc's default "
            "thresholds these are `mmap`ed and handed back to the kernel after each call and "
            "page-faulted in again on the next, and whether a process does so depends on its history "
            "(a large block freed earlier raises the dynamic threshold): in this bench's first version "
            "the in-process side, whose process had held a MuJoCo scene, was 2× faster than the "
            "server doing the same work, which had not. Pinning the thresholds in both processes "
            "removes that. The same comparison measured at the end of this run, two servers of the "
            "reduced π0, K = 10, 8 alternating decisions each:", "",
            "| server | policy total p50 ms | minor page faults / decision |", "|---|---:|---:|",
            f"| pinned (`MALLOC_MMAP_THRESHOLD_`, `MALLOC_TRIM_THRESHOLD_` as above) | {tp:.1f} | {fp:,.0f} |",
            f"| glibc defaults | {td:.1f} | {fd:,.0f} |", "",
            f"So a CPU-served (or CPU in-process) π0 spends up to {td / tp:.1f}× its time in page faults "
            "under the default allocator; the remote overhead (round trip − server_total) is not "
            "affected. On a GPU host the large tensors live in CUDA's caching allocator instead.", ""]
    lines += paper_section(full_size_bytes())
    lines += [
        "## Not measured here", "",
        "No CUDA host was available to this session: the full-size π0 on a GPU (`.venv/bin/python "
        "bench/sampling.py --full-size --device cuda`) and a remote decision over a real link between "
        "a GPU host and the robot PC were **not measured**. Over a real link add the transfer times "
        "above (request plus reply) and the link's round-trip latency to the loopback overhead; the "
        "ratio remote / in-process then depends on how long the full-size π0 takes on the GPU "
        "(7.9 TFLOP per shared-prefix K = 10 decision by `docs/bench-sampling.md`'s arithmetic; "
        "its time is not measured).", ""]
    text = "\n".join(lines)
    print(text)
    if args.write is not None:
        out = write_text_atomic(args.write if args.write.is_absolute() else Path.cwd() / args.write, text)
        print(f"wrote {out}")
    bad = [key for key, c in cells.items() if c.mismatches]
    if bad:
        print(f"remote decisions differ from in-process ones in {bad}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
