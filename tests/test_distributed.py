"""Training over two processes on 127.0.0.1 (jax.distributed, gloo collectives): the run equals the
single-process run on two forced host devices bit for bit, resumes across the same two processes, and a
process that dies, a coordinator that does not answer or mismatched settings end every other process with
one error line."""

import os
import signal
import socket
import subprocess
import sys
import time

from test_cli import TINY, read_run


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(args, port, n=2, env=None, ids=None):
    e = dict(os.environ, **(env or {}))
    e.pop("XLA_FLAGS", None)  # one CPU device per process
    return [subprocess.Popen([sys.executable, "-m", "zson_jax.train", *args, f"coordinator=127.0.0.1:{port}",
                              f"num_processes={n}", f"process_id={i}"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, env=e) for i in (ids if ids is not None else range(n))]


def finish(procs, timeout=300):
    return [(p.wait(timeout=timeout), *p.communicate()) for p in procs]


def one_error_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("[Gloo]")]
    assert len(lines) == 1 and "Traceback" not in err, err[-3000:]
    return lines[0]


def test_two_processes_equal_two_devices_and_resume(tmp_path):
    args = [*TINY, "peer_timeout=120"]
    d = tmp_path / "two"
    out = finish(launch([*args, "total_episodes=100", f"out_dir={d}"], free_port()))
    assert all(rc == 0 for rc, _, _ in out), [e[-2000:] for _, _, e in out]
    out = finish(launch([*args, "total_episodes=200", f"out_dir={d}", "resume=true"], free_port()))
    assert all(rc == 0 for rc, _, _ in out), [e[-2000:] for _, _, e in out]
    assert "resumed from checkpoint" in out[0][2]
    assert "| SSNet (this run" in out[0][1] and out[1][1] == ""  # process 0 alone reports
    ref = tmp_path / "ref"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    r = subprocess.run([sys.executable, "-m", "zson_jax.train", *TINY, "devices=2", "total_episodes=200",
                        f"out_dir={ref}"], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    # Two gloo-connected processes reduce the same two per-device gradients as one process with two devices.
    assert read_run(d) == read_run(ref)
    assert sorted(p.name for p in d.iterdir()) == sorted(p.name for p in ref.iterdir())


def test_a_killed_process_ends_the_other_with_an_error(tmp_path):
    d = tmp_path / "kill"
    procs = launch([*TINY, "total_episodes=1000000", "peer_timeout=10", f"out_dir={d}"], free_port())
    deadline = time.time() + 240
    while time.time() < deadline and not ((d / "metrics.jsonl").exists() and (d / "metrics.jsonl").read_text()):
        time.sleep(0.2)
    assert (d / "metrics.jsonl").exists(), "the run did not start"
    procs[1].send_signal(signal.SIGKILL)
    t0 = time.time()
    rc, _, err = finish(procs[:1], timeout=120)[0]
    assert rc == 2 and time.time() - t0 < 60
    # the failed all-reduce (gloo sees the connection reset), or the watchdog if the collective just waits
    assert one_error_line(err).startswith("error: process 0:") and "another process of the run stopped" in err
    assert (d / "checkpoints").exists() and not (d / "eval.json").exists()


def test_unreachable_coordinator_and_mismatched_settings(tmp_path):
    port = free_port()
    [(rc, _, err)] = finish(launch([*TINY, f"out_dir={tmp_path / 'a'}"], port, ids=[1],
                                   env={"ZSON_INIT_TIMEOUT": "5"}), timeout=120)
    assert rc == 2 and f"process 1: could not join the 2 processes at 127.0.0.1:{port} within 5 s" in \
        one_error_line(err)
    # process 0 alone: it hosts the coordinator, and its peer never comes
    [(rc, _, err)] = finish(launch([*TINY, f"out_dir={tmp_path / 'a'}"], free_port(), ids=[0],
                                   env={"ZSON_INIT_TIMEOUT": "5"}), timeout=120)
    assert rc == 2 and "process 0: could not join the 2 processes" in one_error_line(err)
    assert not (tmp_path / "a").exists()
    port = free_port()
    procs = [launch([*TINY, f"lr={lr}", f"out_dir={tmp_path / 'b'}"], port, ids=[i])[0]
             for i, lr in ((0, "1e-3"), (1, "2e-3"))]
    for rc, _, err in finish(procs, timeout=180):
        assert rc == 2 and "the processes were given different settings" in one_error_line(err)
    assert not (tmp_path / "b").exists()
