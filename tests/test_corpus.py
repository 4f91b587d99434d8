"""Many recordings: `cookstate encode` and `evaluate` with local worker processes and on a real Ray cluster
(started here, `ray start --head`, no mocks): identical stored runs in every mode, a killed worker's
recording retried to the same bytes, a corrupt bag listed alone, Ctrl-C and a lost cluster leaving no
half-written run that the cache could take for complete, and no process behind."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import ray  # noqa: F401,E402 (the cluster extra: the Ray tests run, never skip)
from bagmaker import video_frames, write_bag
from conftest import cli, make_video, run_torch_free
from hypothesis import given, settings
from hypothesis import strategies as st

from cookstate.runtime.stored import raycluster
from cookstate.runtime.stored.corpus import encode_corpus, pairs_in, recordings_in, worker_threads
from cookstate.runtime.stored.embeddingfile import Embeddings
from cookstate.runtime.stored.encodejob import EncodeSettings
from cookstate.runtime.towers.preprocess import Region

REGIONS = ["--region", "entire=10,10,140,100", "--region", "contents=50,40,60,50"]
PROMPTS = ["--prompt", "vaporization:b", "--prompt", "melting:a"]
FLAGS = [*REGIONS, *PROMPTS, "--threads", "1", "--int8"]
TIMESTAMPS = ("started", "finished")


def _bag(path: Path, seconds: float, seed: int, noise_fields: int | None = None) -> Path:
    video = make_video(
        path.with_suffix(".avi"), seconds=seconds, fps=10, size=(160, 120), seed=seed, noise_fields=noise_fields
    )
    write_bag(path, video_frames(video))
    video.unlink()
    return path


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> Path:
    """8 short ROS 1 bags (2-3 s at 10 Hz) in one folder."""
    folder = tmp_path_factory.mktemp("bags")
    for number in range(8):
        _bag(folder / f"run{number}.bag", 2.0 + 0.2 * number, seed=number)
    return folder


@pytest.fixture(scope="module")
def long_bags(tmp_path_factory) -> Path:
    """Four 60-second bags: long enough to be killed or interrupted mid-recording."""
    folder = tmp_path_factory.mktemp("longbags")
    for number in range(4):
        _bag(folder / f"long{number}.bag", 60.0, seed=10 + number, noise_fields=30)
    return folder


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ray_start(tmp: Path, cpus: int = 2) -> tuple[str, subprocess.CompletedProcess]:
    port = _free_port()
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}  # PYTHONPATH too: the workers run this checkout
    command = [str(Path(sys.executable).with_name("ray")), "start", "--head", f"--num-cpus={cpus}", f"--port={port}",
               "--include-dashboard=false", "--disable-usage-stats"]  # fmt: skip
    started = subprocess.run(command, capture_output=True, text=True, env=env, timeout=120, cwd=tmp)
    assert started.returncode == 0, started.stderr
    return f"127.0.0.1:{port}", started


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A real one-machine Ray cluster with 2 CPU slots, for the module, with token authentication (Ray's
    default) through a token of its own, which the drivers started here find through the environment."""
    folder = tmp_path_factory.mktemp("ray")
    (folder / "auth_token").write_text(secrets.token_hex(32))
    os.environ["RAY_AUTH_TOKEN_PATH"] = str(folder / "auth_token")
    address, _ = _ray_start(folder)
    yield address
    subprocess.run([str(Path(sys.executable).with_name("ray")), "stop", "--force"], capture_output=True, timeout=120)


def _stored(folder: Path) -> dict:
    """What must be identical between modes: series.csv and embeddings.f32 bytes, run.json without times."""
    meta = json.loads((folder / "run.json").read_text())
    for key in TIMESTAMPS:
        meta.pop(key)
    meta["encoder"].pop("checked")  # "here" in the first process to open the model, "cached" in the others
    return {
        "series": (folder / "series.csv").read_bytes(),
        "embeddings": (folder / "embeddings.f32").read_bytes(),
        "meta": meta,
    }


def _corpus(corpus: Path) -> dict:
    return {p.name: _stored(p) for p in sorted(corpus.iterdir()) if (p / "run.json").is_file()}


def _encode(model, sources, out, *extra) -> subprocess.CompletedProcess:
    return cli("encode", *sources, "--model", model, *FLAGS, "--out", out, *extra)


def _no_ray_workers_left(timeout: float = 20.0) -> list[str]:
    """Ray worker processes of this machine still running after their driver left (should be none)."""
    deadline = time.monotonic() + timeout
    while True:
        left = []
        for pid in os.listdir("/proc"):
            try:
                title = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
            except OSError:
                continue
            if title.startswith("ray::_RecordingEncoder") or title.startswith("ray::_ProgressBoard"):
                left.append(f"{pid}: {title[:60]}")
        if not left or time.monotonic() > deadline:
            return left
        time.sleep(0.5)


def test_workers_and_ray_store_the_same_runs_and_evaluate_prints_the_same_table(tiny_folder, bags, cluster, tmp_path):
    one = _encode(tiny_folder, [bags], tmp_path / "one")
    assert one.returncode == 0, one.stderr
    two = _encode(tiny_folder, [bags], tmp_path / "two", "--workers", "2")
    assert two.returncode == 0, two.stderr
    # auto: the cluster `ray start` last started on this machine, the module's (this test runs first)
    on_ray = _encode(tiny_folder, [bags], tmp_path / "ray", "--ray", "auto")
    assert on_ray.returncode == 0, on_ray.stderr
    reference = _corpus(tmp_path / "one")
    assert sorted(reference) == [f"run{n}" for n in range(8)]
    assert all(r["meta"]["status"] == "complete" and r["meta"]["samples"] > 0 for r in reference.values())
    assert _corpus(tmp_path / "two") == reference
    assert _corpus(tmp_path / "ray") == reference
    record = json.loads((tmp_path / "ray" / "corpus.json").read_text())
    assert record["backend"] == "ray" and record["workers"] == 2
    assert {r["status"] for r in record["recordings"]} == {"complete"}
    # the table: 8 recordings, every sample counted, nothing failed or reused
    samples = sum(r["meta"]["samples"] for r in reference.values())
    for result in (one, two, on_ray):
        header, row = result.stdout.splitlines()[:2]
        assert header.split() == ["recordings", "samples", "seconds", "samples/s", "failures", "reused"]
        assert row.split()[:2] == ["8", str(samples)] and row.split()[4:] == ["0", "0"]
    again = _encode(tiny_folder, [bags], tmp_path / "two", "--workers", "2")
    assert again.returncode == 0 and again.stderr.count(": reused: ") == 8
    assert again.stdout.splitlines()[1].split()[4:] == ["0", "8"]

    plan = tmp_path / "plan.toml"
    unknown = "".join(f'[[unknown]]\nvideo = "{bags}/run{n}.bag"\nannotated = 1.0\n' for n in range(1, 8))
    plan.write_text(
        f'model = "{tiny_folder}"\nprompts = ["vaporization:b", "melting:a"]\n[regions]\nentire = [10, 10, 140, 100]\n'
        f'[reference]\nvideo = "{bags}/run0.bag"\nannotated = 1.5\n{unknown}'
    )
    tables = {}
    for mode, extra in {"one": [], "two": ["--workers", "2"], "ray": ["--ray", cluster]}.items():
        result = cli("evaluate", plan, "--out", tmp_path / f"eval-{mode}", "--threads", "1", *extra)
        assert result.returncode == 0, result.stderr
        assert result.stderr.count("encoding") == 8
        tables[mode] = result.stdout
        assert (tmp_path / f"eval-{mode}" / "results.csv").read_text().startswith("condition,video,annotated")
    assert tables["one"] == tables["two"] == tables["ray"]
    assert "mean |Diff|" in tables["one"] and "misses" in tables["one"] and "run7" in tables["one"]
    rows = (tmp_path / "eval-one" / "results.csv").read_text().splitlines()
    assert len(rows) == 1 + 7  # one condition (one region) x 7 unknown recordings
    assert json.loads(cli("evaluate", plan, "--out", tmp_path / "eval-one", "--json").stdout)[0]["video"] == "run1"


def test_auto_threads_never_oversubscribe_the_cores():
    cores = len(os.sched_getaffinity(0))
    for workers in (2, 3, 8):
        threads = worker_threads("auto", workers)
        assert threads == 1 or (threads == "auto" and 2 * workers <= cores)
    assert worker_threads(3, 4) == 3  # a number the user gives is taken as given
    assert worker_threads("auto", 1) == "auto"


def _settings(model) -> EncodeSettings:
    regions = tuple(Region.parse(t) for t in REGIONS[1::2])
    return EncodeSettings(str(model), "int8", 1, regions, ("vaporization:b", "melting:a"), 10.0)


@pytest.mark.parametrize("backend", ["workers", "ray"])
def test_a_worker_killed_mid_recording_is_retried_to_the_undisturbed_bytes(
    tiny_folder, long_bags, cluster, tmp_path, backend
):
    pairs = lambda out: pairs_in(out, recordings_in([long_bags]))  # noqa: E731
    encode_corpus(pairs(tmp_path / "sequential"), _settings(tiny_folder), workers=1)
    killed = []

    def kill_once(kind, facts):
        if kind == "samples" and facts["samples"] > 0 and not killed and facts["name"] == "long1":
            killed.append(pids[facts["name"]])
            os.kill(pids[facts["name"]], signal.SIGKILL)
        if kind == "started":
            pids[facts["name"]] = facts["pid"]
        if kind == "retry":
            retries.append((facts["name"], facts["error"]))

    pids: dict[str, int] = {}
    retries: list[tuple[str, str]] = []
    parallel = {"workers": {"workers": 2}, "ray": {"ray": cluster}}[backend]
    summary = encode_corpus(pairs(tmp_path / "killed"), _settings(tiny_folder), on_event=kill_once, **parallel)
    assert killed, "no worker was killed: the recording ended before a progress report"
    ended = [(r["name"], r["status"], r["attempts"]) for r in summary.recordings]
    assert [name for name, _, _ in ended] == ["long0", "long1", "long2", "long3"]
    assert all(status == "complete" for _, status, _ in ended), ended
    # The kill is sent on a report of long1, but it lands a moment later (and for Ray the report itself is late:
    # its board is read every POLL_S), by when the process may have finished long1 and been sent the next. The
    # one it held then is retried, and no other: at the cost of an attempt where it had begun it, else at none.
    assert len(retries) == 1, retries
    name, why = retries[0]
    began = "before it began it (no attempt counted)" not in why
    assert [n for n, _, attempts in ended if attempts == 2] == ([name] if began else []), (ended, retries)
    if backend == "workers":
        assert f"worker process {killed[0]} died (exit -9)" in why
    assert _corpus(tmp_path / "killed") == _corpus(tmp_path / "sequential")
    assert not Path(f"/proc/{killed[0]}").exists()
    assert _no_ray_workers_left() == []


def _state(pid: int) -> str | None:
    """A process's state letter in /proc (R, S, Z for a zombie...); None where it is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return None


def _wait_until_dead(pid: int, timeout: float = 10.0) -> None:
    """Until `pid` and all its threads have exited (a zombie, its parent not having reaped it yet), so its pipe's
    end is closed: the leader turns zombie while its other threads (onnxruntime's) may still hold the files."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        state = _state(pid)
        try:
            if state is None or (state in "ZX" and os.listdir(f"/proc/{pid}/task") == [str(pid)]):
                return
        except FileNotFoundError:  # reaped meanwhile
            return
        time.sleep(0.01)
    raise AssertionError(f"process {pid} did not die within {timeout} s")


@pytest.mark.parametrize("backend", ["workers", "ray"])
def test_a_worker_that_dies_between_two_recordings_costs_none_of_them_an_attempt(
    tiny_folder, bags, tmp_path, backend, request
):
    """A worker killed (the OOM killer, say) right after it reported a recording finished, before the driver
    sends it the next: the next goes to a new worker, and no recording is counted as lost or tried twice. (A Ray
    actor cannot be asked whether it lives before a call: the call fails, and the recording it never started is
    sent again at no attempt's cost.)"""
    source = tmp_path / "three"
    source.mkdir()
    for name in ("run0.bag", "run1.bag", "run2.bag"):
        shutil.copy(bags / name, source / name)
    pairs = lambda out: pairs_in(out, recordings_in([source]))  # noqa: E731
    encode_corpus(pairs(tmp_path / "sequential"), _settings(tiny_folder), workers=1)
    pids: dict[str, int] = {}
    events: list[tuple[str, str, str | None]] = []
    killed: list[int] = []

    def kill_after_its_first(kind, facts):
        events.append((kind, facts["name"], facts.get("error")))
        if kind == "started":
            pids[facts["name"]] = facts["pid"]
        if kind == "finished" and not killed:
            killed.append(pids[facts["name"]])
            os.kill(killed[0], signal.SIGKILL)
            _wait_until_dead(killed[0])  # before the driver's loop goes on to give it the next recording

    # two worker processes or actors (one worker would encode in this one): the first to finish is killed before
    # it gets run2
    parallel = {"ray": request.getfixturevalue("cluster")} if backend == "ray" else {"workers": 2}
    summary = encode_corpus(pairs(tmp_path / "out"), _settings(tiny_folder), on_event=kill_after_its_first, **parallel)
    ended = [(r["name"], r["status"], r["attempts"]) for r in summary.recordings]
    assert ended == [("run0", "complete", 1), ("run1", "complete", 1), ("run2", "complete", 1)], (ended, events)
    # the local pool's send fails, and the job waits for a live worker; Ray's call fails, and it is sent again
    assert all("before it began it (no attempt counted)" in why for kind, _, why in events if kind == "retry"), events
    assert pids["run2"] != killed[0] and os.getpid() not in pids.values()  # run2 ran on a worker alive
    assert _corpus(tmp_path / "out") == _corpus(tmp_path / "sequential")
    assert _no_ray_workers_left() == []


@settings(max_examples=60, deadline=None)
@given(began=st.lists(st.booleans(), min_size=1, max_size=8), retries=st.integers(0, 3))
def test_deaths_cost_attempts_but_one_before_a_start_and_every_recording_ends(began, retries, tmp_path_factory):
    """Both pools count attempts through encodejob.Attempts. Whatever the pattern of deaths (a worker dying before
    or after it began the recording), only one death before a start is free: the recording is sent at most
    retries + 2 times and then ends lost, having cost retries + 1 attempts."""
    from cookstate.runtime.stored.encodejob import Attempts, Recording

    folder = tmp_path_factory.mktemp("deaths")
    job = (Recording("r", folder / "r.bag"), folder / "r")
    counts: dict[str, int] = {}
    tries, queue, results, events = Attempts(counts), [job], {}, []
    sends = 0
    while queue and sends < 20:
        queue.pop(0)
        tries.sent("r")
        sends += 1
        if began[(sends - 1) % len(began)]:
            tries.heard("started", {"name": "r", "pid": 1})
        tries.worker_died(job, "its worker died", retries, queue, results, lambda k, f: events.append((k, f)))
    assert results["r"]["status"] == "error" and results["r"]["attempts"] == counts["r"] == retries + 1
    free = [f for k, f in events if k == "retry" and "no attempt counted" in f["error"]]
    assert len(free) <= 1 and sends == retries + 1 + len(free)
    assert f"on each of {retries + 1} attempts" in results["r"]["error"]


def test_a_corrupt_bag_is_listed_with_its_error_and_the_others_finish(tiny_folder, bags, cluster, tmp_path):
    folder = tmp_path / "bags"
    folder.mkdir()
    for name in ("run0.bag", "run1.bag"):
        shutil.copy(bags / name, folder / name)
    data = (bags / "run2.bag").read_bytes()
    (folder / "broken.bag").write_bytes(data[: len(data) // 3])  # cut off: no index, frames lost
    for mode, extra in {"workers": ["--workers", "2"], "ray": ["--ray", cluster]}.items():
        result = _encode(tiny_folder, [folder], tmp_path / mode, *extra)
        assert result.returncode == 1, result.stderr
        assert result.stdout.splitlines()[1].split()[4] == "1"
        assert "failed: broken" in result.stdout and str(folder / "broken.bag") in result.stdout
        record = {r["name"]: r for r in json.loads((tmp_path / mode / "corpus.json").read_text())["recordings"]}
        assert record["broken"]["status"] == "error" and "broken.bag" in record["broken"]["error"]
        assert record["broken"]["attempts"] == 1  # a fault of the file: not retried
        assert record["run0"]["status"] == record["run1"]["status"] == "complete"
        for name in ("run0", "run1"):
            assert len(Embeddings.load(tmp_path / mode / name).t) > 0


def test_ray_without_ray_installed_is_a_clear_error(tiny_folder, bags, tmp_path):
    code = f"""
import sys
class _NoRay:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] == 'ray':
            raise ImportError('ray is not installed (blocked by the test)')
sys.meta_path.insert(0, _NoRay())
from cookstate.cli import main
sys.exit(main(['encode', '{bags}', '--model', '{tiny_folder}', '--region', 'e=0,0,10,10', '--prompt',
               'melting:a', '--out', '{tmp_path / "c"}', '--ray', 'auto']))
"""
    result = run_torch_free(code)
    assert result.returncode == 2, result.stderr
    assert 'pip install "cookstate[cluster]"' in result.stderr
    assert not (tmp_path / "c").exists()


def _running(pids: list[int]) -> list[str]:
    """Those of `pids` still running (a zombie, ended but not yet reaped, is not), with their command lines."""
    left = []
    for pid in pids:
        if _state(pid) not in (None, "Z"):
            try:
                left.append(f"{pid}: {Path(f'/proc/{pid}/cmdline').read_bytes()[:80]!r}")
            except OSError:  # gone meanwhile
                continue
    return left


def _children(pid: int) -> list[int]:
    """The processes `pid` started, and theirs (from /proc)."""
    parents = {}
    for entry in filter(str.isdigit, os.listdir("/proc")):
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except (OSError, ValueError):
            continue
        parents[int(entry)] = int(stat.rsplit(")", 1)[1].split()[1])
    found, frontier = [], [pid]
    while frontier:
        frontier = [child for child, parent in parents.items() if parent in frontier]
        found += frontier
    return found


def test_ctrl_c_stops_every_worker_and_leaves_no_run_the_cache_takes_for_complete(tiny_folder, long_bags, tmp_path):
    out = tmp_path / "c"
    code = (
        "import sys\nfrom cookstate.cli import main\n"
        f"sys.exit(main({['encode', str(long_bags), '--model', str(tiny_folder), *FLAGS, '--out', str(out), '--workers', '2']!r}))"
    )
    driver = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:  # both workers are writing
        metas = [json.loads(p.read_text()) for p in out.glob("*/run.json") if p.stat().st_size]
        if len(metas) == 2 and all(m.get("status") == "running" for m in metas):  # the first two of four
            break
        time.sleep(0.2)
    workers = _children(driver.pid)
    assert workers, "the driver started no worker processes"
    driver.send_signal(signal.SIGINT)  # at once: a tiny model encodes a 60-s bag in well under a second
    stopped = time.monotonic()
    stdout, stderr = driver.communicate(timeout=60)
    took = time.monotonic() - stopped
    assert driver.returncode == 130, stderr
    # within 3 s, with no process left (a busy worker used to wait 10 s for work after its run was cut)
    assert took < 3.0, f"the driver took {took:.1f} s to stop"
    while time.monotonic() < stopped + 3.0 and _running(workers):  # an orphan exits as init reaps it
        time.sleep(0.05)
    assert _running(workers) == [], f"{time.monotonic() - stopped:.1f} s after SIGINT"
    # the terminal says what corpus.json says: the table, and that it was interrupted
    assert "recordings" in stdout and "failures" in stdout and "failed: long2" in stdout
    assert "interrupted" in stderr
    statuses = {p.parent.name: json.loads(p.read_text())["status"] for p in out.glob("*/run.json")}
    assert statuses and set(statuses.values()) <= {"complete", "interrupted"}
    assert "interrupted" in statuses.values()
    record = json.loads((out / "corpus.json").read_text())
    assert [r["name"] for r in record["recordings"]] == ["long0", "long1", "long2", "long3"]
    started = [entry for entry in record["recordings"] if (out / entry["name"] / "run.json").exists()]
    assert started[:2] == record["recordings"][:2]  # the two that were running at the signal
    for entry in started:  # cut mid-recording (or done before the signal): what its run.json holds, one attempt
        meta = json.loads((out / entry["name"] / "run.json").read_text())
        assert entry["attempts"] == 1 and entry["samples"] == meta["samples"] > 0, entry
    for entry in record["recordings"][len(started) :]:  # never started: not "encoded"
        assert (entry["status"], entry["verdict"], entry["attempts"]) == ("interrupted", "not started", 0), entry
    again = _encode(tiny_folder, [long_bags], out, "--workers", "2")
    assert again.returncode == 0, again.stderr
    assert "its run ended 'interrupted', not complete" in again.stderr


@pytest.mark.parametrize("workers", [1, 2])
def test_ctrl_c_after_a_run_is_stored_but_before_it_is_counted_lists_it_complete(tiny_folder, bags, tmp_path, workers):
    """The stop comes between a run stored whole and the driver hearing of it (a worker's last message on its
    way; in this process, the last progress report): corpus.json says what the folders say."""
    out = tmp_path / "c"
    stopped_with = []

    def ctrl_c_once_a_run_is_stored(kind, facts):
        if kind == "samples" and not stopped_with and _statuses_of(out).get(facts["name"]) == "complete":
            stopped_with.append(facts["name"])
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        encode_corpus(
            pairs_in(out, recordings_in([bags])),
            _settings(tiny_folder),
            workers=workers,
            on_event=ctrl_c_once_a_run_is_stored,
            record=out / "corpus.json",
        )
    assert stopped_with, "no run was stored before the encode ended"
    record = {r["name"]: r for r in json.loads((out / "corpus.json").read_text())["recordings"]}
    entry = record[stopped_with[0]]
    assert entry["status"] == "complete" and entry["samples"] > 0, record
    assert entry["seconds"] is None and entry["attempts"] is None  # not heard: not made up
    on_disk = _statuses_of(out)
    assert {name: entry["status"] for name, entry in record.items() if name in on_disk} == on_disk


def _statuses_of(out: Path) -> dict[str, str]:
    """Each stored run's status by its folder's name (a run's run.json is there from its start: "running")."""
    found = {}
    for path in out.glob("*/run.json"):
        if path.parent.name.startswith("."):  # a stored run on its way in (raycluster.write_stored_run)
            continue
        try:
            found[path.parent.name] = json.loads(path.read_text())["status"]
        except (OSError, ValueError, KeyError):  # being replaced as we read it
            continue
    return found


def _encode_on_ray_until_a_run_is_stored(sources, model, out, address) -> subprocess.Popen:
    """`cookstate encode ... --ray ADDRESS` as a driver process of its own, once its first stored run arrived."""
    code = (
        "import sys\nfrom cookstate.cli import main\n"
        f"sys.exit(main({['encode', str(sources), '--model', str(model), *FLAGS, '--out', str(out), '--ray', address]!r}))"
    )
    driver = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and "complete" not in _statuses_of(out).values():  # the first stored run
        time.sleep(0.05)
    return driver


def test_ctrl_c_on_ray_kills_every_actor_and_writes_nothing_partial(tiny_folder, long_bags, cluster, tmp_path):
    out = tmp_path / "c"
    driver = _encode_on_ray_until_a_run_is_stored(long_bags, tiny_folder, out, cluster)
    driver.send_signal(signal.SIGINT)
    _, stderr = driver.communicate(timeout=60)
    assert driver.returncode == 130, stderr
    record = {r["name"]: r for r in json.loads((out / "corpus.json").read_text())["recordings"]}
    assert {r["status"] for r in record.values()} == {"complete", "interrupted"}, record
    for name, entry in record.items():
        stored = out / name / "run.json"
        assert stored.exists() == (entry["status"] == "complete")
    assert _no_ray_workers_left() == []


def test_the_progress_line_says_recordings_samples_rate_and_eta():
    import io

    from cookstate.runtime.stored.corpus import Progress

    stream = io.StringIO()
    progress = Progress(4, enabled=True, stream=stream)
    progress.event("started", {"name": "a", "expected": 100, "pid": 1})
    progress.event("finished", {"name": "a", "samples": 100, "status": "complete"})
    time.sleep(0.25)  # drawn at most every 0.2 s
    progress.event("samples", {"name": "b", "samples": 50})
    line = stream.getvalue().rsplit("\r", 1)[-1]
    assert "1/4 recordings" in line and "150 samples" in line and "samples/s" in line
    assert "ETA" in line and "ETA ?" not in line  # 250 of ~400 samples left, at the rate so far
    quiet = io.StringIO()
    Progress(4, enabled=False, stream=quiet).event("samples", {"name": "b", "samples": 50})
    assert quiet.getvalue() == ""


def test_the_eta_counts_from_the_known_frame_counts_and_the_first_start():
    """Every recording's samples known before the first is encoded (from the frame counts): the ETA is the
    samples left over the rate since the first start, not a guess from the first recordings; the time
    before the first start (the model loading) is not in the rate."""
    from cookstate.runtime.stored.corpus import Progress

    progress = Progress(3, enabled=False, expected={"a": 100, "b": 300, "c": 600})
    assert progress.eta_s(time.monotonic()) is None  # no rate yet
    time.sleep(0.2)  # loading: not counted
    progress.event("started", {"name": "a", "expected": 100, "pid": 1})
    started = progress.started
    progress.event("samples", {"name": "a", "samples": 50})
    now = started + 2.0  # 50 samples in 2 s: 25 samples/s, 950 samples left
    assert progress.eta_s(now) == pytest.approx(950 / 25)
    progress.event("finished", {"name": "a", "samples": 90, "status": "complete"})  # fewer than expected
    assert progress.eta_s(started + 3.0) == pytest.approx((990 - 90) / 30)


def test_encode_knows_each_videos_samples_before_encoding(tmp_path):
    from conftest import make_video

    from cookstate.runtime.stored.encodejob import EncodeSettings, Recording, expected_samples

    videos = [make_video(tmp_path / f"{n}.avi", seconds=s, fps=30) for n, s in (("a", 2.0), ("b", 3.0))]
    pairs = [(Recording(p.stem, p), tmp_path / p.stem) for p in videos]
    pairs.append((Recording("gone", tmp_path / "missing.avi"), tmp_path / "gone"))
    assert expected_samples(pairs, EncodeSettings(model_dir="unused", rate_hz=10.0)) == {"a": 20, "b": 30}


def test_workers_die_with_a_driver_killed_outright(tiny_folder, long_bags, tmp_path):
    out = tmp_path / "c"
    code = (
        "import sys\nfrom cookstate.cli import main\n"
        f"sys.exit(main({['encode', str(long_bags), '--model', str(tiny_folder), *FLAGS, '--out', str(out), '--workers', '2']!r}))"
    )
    driver = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(list(out.glob("*/run.json"))) < 2:
        time.sleep(0.1)
    workers = _children(driver.pid)
    assert len(workers) >= 2, workers
    driver.kill()  # SIGKILL: no clean-up runs in the driver
    driver.wait(timeout=30)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(Path(f"/proc/{pid}").exists() for pid in workers):
        time.sleep(0.2)
    assert [pid for pid in workers if Path(f"/proc/{pid}").exists()] == []
    statuses = {json.loads(p.read_text())["status"] for p in out.glob("*/run.json")}
    assert "running" in statuses  # killed with their driver: the run.json they left says so
    again = _encode(tiny_folder, [long_bags], out, "--workers", "2")  # never taken for complete
    assert again.returncode == 0 and "its run ended 'running', not complete" in again.stderr


def _cluster_processes(port: int) -> list[int]:
    """The gcs_server and raylet of the cluster whose GCS listens on `port` (by their exact arguments)."""
    found = []
    for entry in filter(str.isdigit, os.listdir("/proc")):
        try:
            argv = Path(f"/proc/{entry}/cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        binary = Path(argv[0]).name
        if binary == "gcs_server" and f"--gcs_server_port={port}" in argv:
            found.append(int(entry))
        elif binary == "raylet" and any(a.startswith("--gcs-address=") and a.endswith(f":{port}") for a in argv):
            found.append(int(entry))
    return found


HEAD_CHECK = """
import sys
from cookstate.runtime.stored.encodejob import EncodeSettings
from cookstate.runtime.stored.raycluster import ClusterLost, RayPool
pool = RayPool(sys.argv[1], EncodeSettings(sys.argv[2], "fp32", 1, (), ("melting:b",)))
pool._check_head()
print("answered", flush=True)
sys.stdin.readline()  # the head is killed meanwhile
try:
    pool._check_head()
    print("answered again", flush=True)
except ClusterLost as lost:
    print(f"lost: {lost}", flush=True)
"""


def test_a_cluster_whose_head_is_killed_is_lost_even_while_an_actor_still_answers(tiny_folder, tmp_path):
    """CI saw 4 recordings 'fail' (exit 1) on a killed cluster: the progress board, an actor, outlived its head
    for a while and answered, so the encodes' errors were taken for the workers' own. Whether the head answers is
    asked of the head (its GCS), and is ClusterLost (exit 2) where it does not."""
    address, _ = _ray_start(tmp_path)
    port = int(address.rsplit(":", 1)[1])
    driver = subprocess.Popen([sys.executable, "-c", HEAD_CHECK, address, str(tiny_folder)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert driver.stdout.readline().strip() == "answered", driver.stderr.read()
        for pid in _cluster_processes(port):
            os.kill(pid, signal.SIGKILL)
        started = time.monotonic()
        driver.stdin.write("\n")
        driver.stdin.flush()
        said = driver.stdout.readline().strip()
        assert said.startswith(f"lost: lost the Ray cluster at {address}"), (said, driver.stderr.read())
        assert time.monotonic() - started < raycluster.CLUSTER_TIMEOUT_S + 10
    finally:
        driver.kill()
        driver.communicate(timeout=60)


def test_losing_the_cluster_mid_run_keeps_what_finished_and_lists_the_rest(tiny_folder, long_bags, cluster, tmp_path):
    address, _ = _ray_start(tmp_path)  # a cluster of its own, to lose
    port = int(address.rsplit(":", 1)[1])
    out = tmp_path / "c"
    driver = _encode_on_ray_until_a_run_is_stored(long_bags, tiny_folder, out, address)
    head = _cluster_processes(port)
    assert len(head) == 2, head
    for pid in head:
        os.kill(pid, signal.SIGKILL)
    _, stderr = driver.communicate(timeout=180)
    assert driver.returncode == 2, stderr
    assert f"lost the Ray cluster at {address}" in stderr and "run the same command again" in stderr
    record = {r["name"]: r for r in json.loads((out / "corpus.json").read_text())["recordings"]}
    finished = [n for n, r in record.items() if r["status"] == "complete"]
    assert finished and len(finished) < 4, record
    for name, entry in record.items():
        if name in finished:
            assert len(Embeddings.load(out / name).t) == entry["samples"] > 0
        else:  # nothing of it in the corpus that the cache could take for complete
            assert entry["status"] == "error" and "lost the Ray cluster" in entry["error"]
            assert not (out / name / "run.json").exists()
    assert _no_ray_workers_left() == []
    again = _encode(tiny_folder, [long_bags], out, "--ray", cluster)
    assert again.returncode == 0, again.stderr
    assert again.stderr.count(": reused: ") == len(finished)


def test_an_oserror_of_ours_during_a_ray_run_is_not_called_a_lost_cluster(tiny_folder, bags, cluster, tmp_path):
    """Only Ray's calls say a lost cluster: an OSError of this process (a full disk, a closed stderr, here from the
    progress callback) during a Ray run is itself, not "lost the Ray cluster ... run the same command again"."""

    def full_disk(kind, facts):
        if kind == "started":
            raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space left on device"):
        encode_corpus(pairs_in(tmp_path / "c", recordings_in([bags])), _settings(tiny_folder), ray=cluster,
                      on_event=full_disk)  # fmt: skip
    assert _no_ray_workers_left() == []


@pytest.mark.parametrize(
    "failure",
    [OSError("Connection reset by peer"), ConnectionResetError(104, "Connection reset by peer"), BrokenPipeError(32, "x"),
     ray.exceptions.GetTimeoutError("Get timed out"), ray.exceptions.RpcError("unavailable")],
    ids=["bare-IOError", "reset", "broken-pipe", "timeout", "rpc"],
)  # fmt: skip
def test_each_way_ray_says_a_lost_cluster_is_cluster_lost_and_names_the_address(failure):
    """CI saw `encode --ray` on a killed cluster end with exit 1 and "error: Connection reset by peer": Ray's core
    worker says a failed IO status as a bare OSError (no errno; not a ConnectionError), which the pool let out.
    Every way Ray says it is ClusterLost (exit 2, "run the same command again"); an error of ours is not."""
    with pytest.raises(
        raycluster.ClusterLost, match=r"lost the Ray cluster at 10\.0\.0\.9:6379 .*run the same command"
    ):
        with raycluster.lost_cluster_on_failure("10.0.0.9:6379"):
            raise failure
    with pytest.raises(KeyError):
        with raycluster.lost_cluster_on_failure("10.0.0.9:6379"):
            raise KeyError("ours")


def _int8_is_fp32_graph(folder: Path) -> None:
    """The manifest of an export whose int8 entry is the fp32 graph by design (FastViT/MobileCLIP towers)."""
    from cookstate.runtime.towers.manifest import read_manifest, write_manifest

    manifest = read_manifest(folder)
    manifest["image_encoder"]["int8"] = {"file": "image_encoder.onnx", "input": "image", "quantized": False,
                                         "reason": "int8 measured no gain on this family"}  # fmt: skip
    (folder / "image_encoder.int8.onnx").unlink()
    del manifest["files"]["image_encoder.int8.onnx"]
    for name in [n for n in manifest["files"] if n.startswith("int8_check/")]:
        del manifest["files"][name]
    write_manifest(folder, manifest)


@pytest.mark.parametrize("backend", ["workers", "ray"])
def test_encode_with_an_int8_entry_that_is_the_fp32_graph_works_everywhere(
    tiny_folder, bags, cluster, copy_folder, tmp_path, backend
):
    """Done when: `encode --ray` works with a model whose int8 entry is the fp32 graph (its file was never shipped)."""
    folder = copy_folder(tiny_folder)
    _int8_is_fp32_graph(folder)
    extra = ["--ray", cluster] if backend == "ray" else ["--workers", "2"]
    result = _encode(folder, [bags / "run0.bag", bags / "run1.bag"], tmp_path / "c", *extra)
    assert result.returncode == 0, result.stderr
    for name in ("run0", "run1"):
        encoder = json.loads((tmp_path / "c" / name / "run.json").read_text())["encoder"]
        assert encoder["precision"] == "fp32" and "no gain on this family" in encoder["reason"]
    assert "encoder: fp32 on " in result.stdout + result.stderr


def test_a_ray_worker_that_cannot_load_the_model_says_why_in_one_line(
    tiny_folder, bags, cluster, copy_folder, tmp_path
):
    folder = copy_folder(tiny_folder)
    _int8_is_fp32_graph(folder)
    result = _encode(folder, [bags / "run0.bag"], tmp_path / "c", "--ray", cluster, "--require-int8")
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if "cannot load the model" in line]
    assert len(lines) == 1 and "--require-int8" in lines[0], result.stderr
    assert "\x1b[" not in result.stderr and "Traceback" not in result.stderr


def test_a_ray_model_folder_is_shipped_with_the_fp32_fallback_and_remade_where_damaged(tiny_folder):
    from cookstate.runtime.stored.encodejob import EncodeSettings
    from cookstate.runtime.stored.raycluster import materialise, model_files

    int8 = model_files(EncodeSettings(str(tiny_folder), "int8", 1, (), ("melting:b",)))
    assert {"image_encoder.int8.onnx", "image_encoder.onnx", "int8_check/images.npy"} <= set(int8)
    assert "text_encoder.onnx" not in int8  # no ad-hoc sentences: the text tower stays home
    fp32 = model_files(EncodeSettings(str(tiny_folder), "fp32", 1, (), ("melting:b",)))
    assert "image_encoder.int8.onnx" not in fp32 and "int8_check/images.npy" not in fp32
    folder = materialise(int8)
    assert materialise(int8) == folder
    damaged = folder / "image_encoder.int8.onnx"
    damaged.write_bytes(damaged.read_bytes()[:1000])  # cut off: another actor's folder is not trusted as it is
    assert materialise(int8) == folder and damaged.read_bytes() == int8["image_encoder.int8.onnx"]
