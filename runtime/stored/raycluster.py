"""corpus.py's recordings encoded on a Ray cluster: one actor per worker slot, each holding a loaded model.

Imported only for `--ray` (Ray is the `cluster` extra, never imported by the rest of the runtime).

- The model folder reaches every node through Ray's object store, not a shared filesystem: the driver puts
  the bytes of the files this encode needs (the manifest, the image encoder at its precision, the prompt
  sets, the text tower only where ad-hoc sentences are scored) once; each actor writes them into a folder
  of its node's temp directory keyed by their content, and loads it with Model, which checks every sha256
  as at every load. A node already holding that folder loads it again (and checks it again).
- Recordings must be readable on the nodes at the path the driver gives (a shared filesystem or mount); a
  node that cannot read one reports it naming the path, and the recording is listed as failed.
- Each actor encodes into a temp folder on its node and returns the stored run's files (series.csv,
  run.json, embeddings.f32: ~2.4 MB for 60 s of two 512-d regions at 10 Hz); the driver writes them into
  CORPUS/NAME, replacing the folder whole (a new folder renamed into place), so the corpus needs no shared
  filesystem and never holds a half-copied run. run.json's model_dir is the driver's folder.
- Faults: an actor that dies (SIGKILL, a lost node) is replaced by a new one and its recording retried;
  Ctrl-C kills every actor, and a recording it stopped leaves nothing in the corpus (its old folder, if
  any, is as it was); corpus.json lists it "interrupted".
- Workers must run this cookstate: the driver compares a hash of its runtime's source with each actor's
  and refuses a cluster that runs another (where PYTHONPATH points the driver at a checkout, the actors get
  it too, through runtime_env).
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import shutil
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

from ..base.errors import CookstateError
from ..base.files import atomic_write_bytes, sha256_file
from ..base.folderlock import hold_folder
from ..towers.imageencoder import check_files
from ..towers.prompts import PromptPair
from .embeddingfile import EMBEDDINGS
from .encodejob import Attempts, EncodeSettings, Recording, encode_recording, load_model, share_cores
from .runrecord import RUN_META
from .seriescsv import SERIES

INSTALL = 'pip install "cookstate[cluster]"'
RUN_FILES = (SERIES, RUN_META, EMBEDDINGS)
POLL_S = 0.25  # the driver's wait for a result between progress reads
# The progress board (on the driver's node) not answering within this: the cluster is lost. Well under the
# 60 s after which Ray itself ends a driver that cannot reach its GCS, so the driver can still say what it has.
CLUSTER_TIMEOUT_S = 15.0


class ClusterLost(CookstateError):
    """The driver lost its Ray cluster mid-run: what finished is stored, the rest is listed as failed."""


@contextmanager
def lost_cluster_on_failure(address: str):
    """Ray calls to the cluster at `address`, whose failures on a cluster that is gone come out as ClusterLost.
    Ray says a lost cluster in three ways: its own errors (RayError: a timeout, an RpcError), a broken pipe or
    socket (ConnectionError), and, from its core worker's IO status, a bare OSError("Connection reset by peer")
    with no errno (CI saw that one end `encode --ray` with exit 1 instead of 2). Only Ray calls go in here: an
    OSError of this machine's disk while a run is stored is that, not a lost cluster."""
    from ray.exceptions import RayError

    try:
        yield
    except (RayError, OSError) as exc:
        raise ClusterLost(
            f"lost the Ray cluster at {address} ({type(exc).__name__}); the recordings that "
            "finished before are stored: run the same command again to encode the rest"
        ) from None


def import_ray():
    try:
        import ray
    except ImportError:
        raise CookstateError(f"--ray needs Ray, which is not installed: {INSTALL}") from None
    return ray


def code_fingerprint() -> str:
    """sha256 of this runtime's Python sources: the same on the driver and on every actor, or they differ."""
    digest = hashlib.sha256()
    runtime = Path(__file__).resolve().parents[1]
    for path in sorted(runtime.rglob("*.py")):
        digest.update(str(path.relative_to(runtime)).encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


def model_files(settings: EncodeSettings) -> dict[str, bytes]:
    """The bytes of the model folder's files this encode needs, by name."""
    from ..towers.manifest import MANIFEST, read_manifest

    folder = Path(settings.model_dir)
    manifest = read_manifest(folder)
    names = [MANIFEST, *(n for n in manifest["files"] if n in needed_files(manifest, settings))]
    files = {}
    for name in names:
        try:
            files[name] = (folder / name).read_bytes()
        except OSError as exc:
            raise CookstateError(f"cannot read {folder / name}: {exc.strerror or exc}") from None
    return files


def needed_files(manifest: dict, settings: EncodeSettings) -> set[str]:
    """The model folder's files an encode at `settings` may open: the prompt sets, the text tower where ad-hoc
    sentences are scored, and the image encoder at its precision, which for int8 is the int8 graph, its check
    files and the fp32 graph (what runs where int8 is not accurate on the worker's CPU, and what an int8
    entry names where int8 was not worth it)."""
    encoders = manifest["image_encoder"]
    wanted = {encoders[settings.precision]["file"]}
    if settings.precision == "int8":
        wanted |= set(check_files(encoders["int8"])) | ({encoders["fp32"]["file"]} if "fp32" in encoders else set())
    wanted |= {entry["file"] for entry in manifest["prompt_sets"].values()}
    if manifest.get("text_encoder") and any(isinstance(p, PromptPair) for p in settings.prompts):
        wanted.add(manifest["text_encoder"]["file"])
    return wanted


def materialise(files: dict[str, bytes]) -> Path:
    """The model files in a folder of this node's temp directory named by their content (made once per
    node). A folder already there (another actor's) is used only where every file matches the bytes shipped;
    one that does not (a file changed or cut off since) is made again."""
    digest = hashlib.sha256()
    for name in sorted(files):
        digest.update(name.encode() + b"\0" + hashlib.sha256(files[name]).digest())
    root = Path(tempfile.gettempdir()) / "cookstate-ray-models"
    folder = root / digest.hexdigest()[:32]
    if folder.is_dir() and not _holds(folder, files):
        stale = folder.with_name(f".stale-{folder.name}-{os.getpid()}")
        try:
            os.rename(folder, stale)
        except OSError:  # another actor moved it first
            pass
        shutil.rmtree(stale, ignore_errors=True)
    if not folder.is_dir():
        root.mkdir(parents=True, exist_ok=True)
        scratch = Path(tempfile.mkdtemp(prefix=".incoming-", dir=root))
        for name, data in files.items():
            (scratch / name).parent.mkdir(parents=True, exist_ok=True)
            (scratch / name).write_bytes(data)
        try:
            os.rename(scratch, folder)
        except OSError:  # another actor on this node was first
            shutil.rmtree(scratch, ignore_errors=True)
    return folder


def _last_line(exc: BaseException) -> str:
    """The last line of a Ray error, without its terminal colour codes."""
    lines = [line for line in re.sub(r"\x1b\[[0-9;]*m", "", str(exc)).splitlines() if line.strip()]
    return lines[-1].strip() if lines else type(exc).__name__


def _holds(folder: Path, files: dict[str, bytes]) -> bool:
    """Every file of `files` is in `folder` with these bytes (by sha256)."""
    for name, data in files.items():
        try:
            if sha256_file(folder / name) != hashlib.sha256(data).hexdigest():
                return False
        except OSError:
            return False
    return True


class _RecordingEncoder:
    """A Ray actor: one model loaded from the shipped files, encoding one recording per call."""

    def __init__(self, settings: EncodeSettings, files: dict[str, bytes], board):
        self.settings, self.board = settings, board
        share_cores(settings.threads)
        self.model, self.error = None, None
        try:
            self.model = load_model(settings, materialise(files))
        except Exception as exc:  # said by ready() in one line, not as Ray's traceback of a failed actor
            self.error = str(exc) if isinstance(exc, CookstateError) else f"{type(exc).__name__}: {exc}"

    def ready(self) -> dict:
        import socket

        return {"pid": os.getpid(), "node": socket.gethostname(), "code": code_fingerprint(), "error": self.error,
                "threads": self.model.threads if self.model is not None else None}  # fmt: skip

    def encode(self, recording: Recording) -> tuple[dict, dict[str, bytes]]:
        def report(kind: str, facts: dict) -> None:
            self.board.post.remote(kind, {"name": recording.name, **facts})

        with tempfile.TemporaryDirectory(prefix="cookstate-ray-run-") as scratch:
            folder = Path(scratch) / recording.name
            try:
                if self.model is None:  # ready() said why; the driver never sends work to such an actor
                    raise CookstateError(self.error or "the model did not load")
                result = encode_recording(self.model, self.settings, recording, folder, report)
            except Exception as exc:  # a fault of ours, not the process's: reported, not retried
                result = {"name": recording.name, "path": str(recording.path), "status": "error", "samples": 0,
                          "seconds": 0.0, "error": f"{recording.path}: {type(exc).__name__}: {exc}"}  # fmt: skip
            files = {n: (folder / n).read_bytes() for n in RUN_FILES if (folder / n).is_file()}
        return result, files


class _ProgressBoard:
    """A Ray actor the encoders post their progress to; the driver collects it."""

    def __init__(self):
        self.events: list[tuple[str, dict]] = []

    def post(self, kind: str, facts: dict) -> None:
        self.events.append((kind, facts))

    def take(self) -> list[tuple[str, dict]]:
        events, self.events = self.events, []
        return events

    def head_answers(self) -> bool:
        """Asks the cluster's head (its GCS) for the nodes: an actor's process can outlive the head's raylet and
        GCS for a while, and answer its own calls, so only a call to the head says that the cluster is there."""
        import ray

        return bool(ray.nodes())


def write_stored_run(folder: Path, files: dict[str, bytes], model_dir: str) -> None:
    """A stored run returned by an actor, in place of what `folder` held, whole or not at all; under the
    folder's lock (folderlock.hold_folder), so that a folder another process writes (a local encode of the same
    corpus) is refused, naming it, never renamed aside and deleted under that writer."""
    from .runrecord import RunRecord

    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=f".{folder.name}.incoming-", dir=folder.parent))
    try:
        for name, data in files.items():
            if name == RUN_META:  # the model folder the driver knows, not the actor's copy of it
                (scratch / name).write_bytes(data)
                record = RunRecord.read(scratch)
                if record is not None:
                    record.with_facts(model_dir=str(Path(model_dir).absolute())).write(scratch)
                continue
            atomic_write_bytes(scratch / name, data)
        with hold_folder(folder, "the stored run"):  # the lock file moves aside with the old folder
            old = folder.with_name(f".{folder.name}.old-{os.getpid()}")
            os.rename(folder, old)
            os.rename(scratch, folder)
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(scratch, ignore_errors=True)
        raise


class RayPool:
    """Actors on the cluster at `address` ("auto": the one this machine belongs to; "local": a new one-machine
    cluster for this command; else HOST:PORT); `slots`: how many (default: CPUs over threads per actor)."""

    def __init__(self, address: str, settings: EncodeSettings, slots: int | None = None):
        ray = self.ray = import_ray()
        started = time.monotonic()
        threads = settings.threads if isinstance(settings.threads, int) else 1  # "auto": one per CPU slot
        self.settings = EncodeSettings(**{**settings.__dict__, "threads": threads})
        self.cpus = threads
        env = {"env_vars": {"PYTHONPATH": os.environ["PYTHONPATH"]}} if os.environ.get("PYTHONPATH") else None
        try:
            if address == "local":
                ray.init(
                    address="local", num_cpus=slots * threads if slots else None, runtime_env=env, log_to_driver=False
                )
            else:
                ray.init(address=address, runtime_env=env, log_to_driver=False, logging_level=logging.WARNING)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise CookstateError(f"cannot connect to the Ray cluster at {address}: {exc}") from None
        self.address = address
        files = model_files(self.settings)
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        with lost_cluster_on_failure(address):  # connected, and lost before the first recording
            self.slots = slots or max(1, int(ray.cluster_resources().get("CPU", 1)) // threads)
            self.files_ref = ray.put(files)
            # on the driver's own node: where it is lost, so is the driver's link to the cluster
            here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=False)
            self.board = ray.remote(num_cpus=0, scheduling_strategy=here)(_ProgressBoard).remote()
        self.actor_class = ray.remote(num_cpus=threads, max_restarts=0, max_task_retries=0)(_RecordingEncoder)
        self.actors: list = []
        self.shutdown_s = 0.0
        self.connect_s = time.monotonic() - started  # ray.init and the model files put into the object store

    def _start(self):
        actor = self.actor_class.remote(self.settings, self.files_ref, self.board)
        self.actors.append(actor)
        return actor

    def _progress(self) -> list[tuple[str, dict]]:
        """The progress posted since the last call; ClusterLost where the board does not answer."""
        return self._ask_board(self.board.take)

    def _check_head(self) -> None:
        """ClusterLost where the cluster's head does not answer within CLUSTER_TIMEOUT_S."""
        self._ask_board(self.board.head_answers)

    def _ask_board(self, method):
        """A call of the board's, answered within CLUSTER_TIMEOUT_S, or ClusterLost: the board lives on the driver's
        own node, so where it (or the head it asks) does not answer, the cluster is gone for us."""
        with lost_cluster_on_failure(self.address):
            return self.ray.get(method.remote(), timeout=CLUSTER_TIMEOUT_S)

    def _check(self, actor) -> None:
        facts = self.ray.get(actor.ready.remote())
        if facts["error"] is not None:
            raise CookstateError(f"the Ray worker on {facts['node']} cannot load the model: {facts['error']}")
        if facts["code"] != code_fingerprint():
            raise CookstateError(
                f"the Ray worker on {facts['node']} (pid {facts['pid']}) runs another cookstate than this driver; "
                "install the same version on every node"
            )

    def run(
        self,
        jobs: list[tuple[Recording, Path]],
        on_event: Callable[[str, dict], None],
        retries: int,
        results: dict,
        attempts: dict[str, int],
    ) -> None:
        ray = self.ray
        from ray.exceptions import RayActorError, RayError, RayTaskError

        queue = list(jobs)
        running: dict = {}  # object ref -> (actor, job, when it was sent)
        idle: list = []
        tries = Attempts(attempts)
        try:
            with lost_cluster_on_failure(self.address):
                for _ in range(min(self.slots, len(queue))):
                    actor = self._start()
                    try:
                        self._check(actor)
                    except (RayTaskError, RayActorError) as exc:  # the actor's process died while it loaded
                        why = _last_line(exc)
                        raise CookstateError(f"a Ray worker died while it loaded the model: {why}") from None
                    idle.append(actor)
            while len(results) < len(jobs):
                # Ray's calls in here, and only they: an OSError of the disk or of stderr is not a lost cluster
                with lost_cluster_on_failure(self.address):
                    while idle and queue:
                        actor, job = idle.pop(), queue.pop(0)
                        tries.sent(job[0].name)
                        running[actor.encode.remote(job[0])] = (actor, job, time.monotonic())
                    done, _ = ray.wait(list(running), num_returns=1, timeout=POLL_S)
                    events = self._progress()
                    returned, died = [], []  # (actor, job, sent, result, files); (actor, job, error)
                    for ref in done:
                        actor, job, sent = running.pop(ref)
                        try:
                            returned.append((actor, job, sent, *ray.get(ref)))
                        except RayError as exc:  # the actor's process or node is gone, or the result with it
                            died.append((actor, job, exc))
                    if died:
                        # is the cluster still there? (a lost raylet takes its workers, the board among them,
                        # within moments; a new actor on a lost cluster would wait forever)
                        time.sleep(1.0)
                        events += self._progress()  # a dead actor's "started", where it began its recording
                        self._check_head()  # CI saw the board answer on a killed cluster: 4 recordings "failed"
                for kind, facts in events:
                    tries.heard(kind, facts)
                    if facts["name"] not in results:
                        on_event(kind, facts)
                for actor, job, error in died:
                    self.actors.remove(actor)
                    why = f"its Ray worker died ({type(error).__name__})"
                    tries.worker_died(job, why, retries, queue, results, on_event)
                for actor, (recording, folder), sent, result, files in returned:
                    if files:
                        try:
                            write_stored_run(folder, files, self.settings.model_dir)
                        except CookstateError as exc:  # another process writes the folder: this result is not stored
                            result.update(status="error", error=f"{recording.path}: not stored: {exc}")
                    # what Ray adds to the encode: the call, the files' way back, writing them here
                    result["overhead_s"] = round(time.monotonic() - sent - result["seconds"], 3)
                    result["attempts"] = attempts[recording.name]
                    results[recording.name] = result
                    on_event("finished", result)
                    idle.append(actor)
                with lost_cluster_on_failure(self.address):  # a new actor for each dead one, while work is left
                    for _ in range(len(died) if queue else 0):
                        idle.append(self._start())
        finally:
            self.close()

    def close(self) -> None:
        """Kills every actor (a recording in hand stops where it is) and leaves the cluster."""
        for actor in [*self.actors, self.board]:
            try:
                self.ray.kill(actor)
            except Exception:  # already dead, or the cluster is gone
                pass
        self.actors.clear()
        started = time.monotonic()
        try:
            self.ray.shutdown()
        except OSError:  # a cluster that is gone can break the pipe to it: nothing is left to leave
            pass
        self.shutdown_s = time.monotonic() - started
