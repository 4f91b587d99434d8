"""The persistent sentence cache (runtime/towers/sentencecache.py): a sentence goes through the text tower once per
tower, ever; two processes share it; Ctrl-C keeps what was encoded; an unusable cache is warned about once."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import run_torch_free
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cookstate.runtime.towers import texttower as text_module
from cookstate.runtime.towers.scoring import TextSide
from cookstate.runtime.towers.sentencecache import CACHE_FILE, SentenceCache, cache_dir

EMBED_AND_REPORT = """
import hashlib, json, sys
from cookstate.runtime.towers.scoring import TextSide
text = TextSide.open({folder!r}, threads=1)
vectors = text.embed_sentences({sentences!r})
print(json.dumps({{"embedded": text.sentences_embedded, "cached": text.sentences_from_cache,
                  "digest": hashlib.sha256(vectors.tobytes()).hexdigest()}}))
"""


def _embed_in_new_process(folder: Path, sentences: list[str]) -> tuple[dict, str]:
    import json

    result = run_torch_free(EMBED_AND_REPORT.format(folder=str(folder), sentences=sentences))
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.splitlines()[-1]), result.stderr


def _rows(folder: Path) -> int:
    with sqlite3.connect(folder / CACHE_FILE) as db:
        return db.execute("SELECT COUNT(*) FROM sentences").fetchone()[0]


def test_the_cache_folder_follows_cookstate_cache_dir_then_xdg_then_home(monkeypatch, tmp_path):
    monkeypatch.setenv("COOKSTATE_CACHE_DIR", str(tmp_path / "moved"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "moved"
    monkeypatch.delenv("COOKSTATE_CACHE_DIR")
    assert cache_dir() == tmp_path / "xdg" / "cookstate"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/path")  # the XDG spec: a relative path is to be ignored
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == tmp_path / "home" / ".cache" / "cookstate"


def test_the_tests_never_touch_the_users_cache(private_sentence_cache):
    assert cache_dir() == private_sentence_cache


def test_a_sentence_embedded_in_one_process_is_read_by_the_next_bit_for_bit(tiny_folder, fresh_cache):
    sentences = ["Water boiling hard in a pot", "Still water in a pot", "Melted butter"]
    first, _ = _embed_in_new_process(tiny_folder, sentences)
    assert first["embedded"] == 3 and first["cached"] == 0 and _rows(fresh_cache) == 3
    second, _ = _embed_in_new_process(tiny_folder, [*sentences, "A new one"])
    assert second["embedded"] == 1 and second["cached"] == 3
    third, _ = _embed_in_new_process(tiny_folder, sentences)
    assert third == {"embedded": 0, "cached": 3, "digest": first["digest"]}  # the same bytes as the tower's


def test_sentences_that_clean_alike_share_an_entry_and_each_tower_has_its_own(tiny_folder, vitb32_folder, fresh_cache):
    tiny = TextSide.open(tiny_folder, threads=1)
    tiny.embed_sentences(["Boiling  water", "boiling water", "BOILING WATER &amp; steam"])
    assert _rows(fresh_cache) == 2  # open_clip's cleaning: spaces and case do not make new ids
    other = TextSide.open(tiny_folder, threads=1)
    other.embed_sentences(["  Boiling water", "boiling water & steam"])
    assert other.sentences_embedded == 0 and other.sentences_from_cache == 2
    big = TextSide.open(vitb32_folder, threads=1)
    vector = big.embed_sentences(["boiling water"])
    assert big.sentences_embedded == 1 and vector.shape == (1, 512) and _rows(fresh_cache) == 3


def test_ctrl_c_keeps_every_batch_encoded_before_it(tiny_folder, fresh_cache, monkeypatch):
    sentences = [f"A pot at state {i}" for i in range(3 * text_module.TEXT_BATCH + 5)]
    encode = text_module.TextEncoder.encode
    calls = []

    def interrupted_on_the_third_batch(self, batch):
        calls.append(len(batch))
        if len(calls) == 3:
            raise KeyboardInterrupt
        return encode(self, batch)

    monkeypatch.setattr(text_module.TextEncoder, "encode", interrupted_on_the_third_batch)
    with pytest.raises(KeyboardInterrupt):
        TextSide.open(tiny_folder, threads=1).embed_sentences(sentences)
    assert _rows(fresh_cache) == 2 * text_module.TEXT_BATCH
    monkeypatch.setattr(text_module.TextEncoder, "encode", encode)
    again = TextSide.open(tiny_folder, threads=1)
    vectors = again.embed_sentences(sentences)
    assert again.sentences_from_cache == 2 * text_module.TEXT_BATCH
    assert again.sentences_embedded == len(sentences) - 2 * text_module.TEXT_BATCH
    fresh = text_module.TextEncoder(tiny_folder, again.manifest, 1)(sentences)
    assert np.array_equal(vectors, fresh)


def test_two_processes_embedding_at_once_share_the_cache(tiny_folder, fresh_cache):
    first = [f"Soup at stage {i}" for i in range(300)]
    second = [f"Soup at stage {i}" for i in range(150, 450)]  # half of them the same
    code = [EMBED_AND_REPORT.format(folder=str(tiny_folder), sentences=s) for s in (first, second)]
    processes = [
        subprocess.Popen([sys.executable, "-c", c], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for c in code
    ]
    outputs = [p.communicate(timeout=300) for p in processes]
    for process, (_, err) in zip(processes, outputs):
        assert process.returncode == 0, err
        assert "WARNING" not in err, err  # no "database is locked": the writers took turns
    assert _rows(fresh_cache) == 450
    with sqlite3.connect(fresh_cache / CACHE_FILE) as db:
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    text = TextSide.open(tiny_folder, threads=1)
    cached = text.embed_sentences(sorted(set(first + second)))
    assert text.sentences_embedded == 0
    expected = text_module.TextEncoder(tiny_folder, text.manifest, 1)(sorted(set(first + second)))
    assert np.array_equal(cached, expected)


@pytest.mark.parametrize("damage", ["under a file", "not a database"])
def test_an_unusable_cache_is_warned_about_once_and_the_sentences_are_still_embedded(
    tiny_folder, tmp_path, monkeypatch, capsys, damage
):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    folder = blocker / "cache" if damage == "under a file" else tmp_path / "garbage"
    if damage == "not a database":
        folder.mkdir()
        (folder / CACHE_FILE).write_bytes(b"this is no SQLite file" * 100)
    monkeypatch.setenv("COOKSTATE_CACHE_DIR", str(folder))
    capsys.readouterr()
    first = TextSide.open(tiny_folder, threads=1)
    vectors = first.embed_sentences(["Boiling water", "Still water"])
    TextSide.open(tiny_folder, threads=1).embed_sentences(["Boiling water", "Melted butter"])
    warnings = [line for line in capsys.readouterr().err.splitlines() if "sentence cache" in line]
    assert len(warnings) == 1 and str(folder) in warnings[0] and "COOKSTATE_CACHE_DIR" in warnings[0], warnings
    assert vectors.shape == (2, 64) and np.isfinite(vectors).all() and first.sentences_embedded == 2


def test_a_damaged_row_is_embedded_again_and_replaced(tiny_folder, fresh_cache):
    text = TextSide.open(tiny_folder, threads=1)
    good = text.embed_sentences(["Boiling water"])
    with sqlite3.connect(fresh_cache / CACHE_FILE) as db:
        db.execute("UPDATE sentences SET vector = ?", (b"\x00\x00\xc0\x7f" * 64,))  # NaN everywhere
    again = TextSide.open(tiny_folder, threads=1)
    assert np.array_equal(again.embed_sentences(["Boiling water"]), good) and again.sentences_embedded == 1
    last = TextSide.open(tiny_folder, threads=1)
    last.embed_sentences(["Boiling water"])
    assert last.sentences_from_cache == 1


def test_a_blank_sentence_is_refused_even_where_the_cache_could_answer(tiny_folder):
    with pytest.raises(Exception, match="non-empty"):
        TextSide.open(tiny_folder).embed_sentences(["  "])


def test_the_cache_class_keeps_towers_apart_and_ignores_vectors_of_another_width(tmp_path):
    cache = SentenceCache(tmp_path, dim=4)
    cache.store("tower-a", [("boiling water", 4, np.arange(4, dtype=np.float32))])
    cache.store("tower-b", [("boiling water", 4, np.ones(3, dtype=np.float32))])
    assert cache.lookup("tower-a", ["boiling water"])["boiling water"][1].tolist() == [0, 1, 2, 3]
    assert cache.lookup("tower-b", ["boiling water"]) == {}  # three values where the tower gives four
    assert cache.lookup("tower-c", ["boiling water"]) == {}


def test_select_and_rescore_in_new_processes_read_what_an_earlier_one_embedded(tiny_folder, tmp_path, fresh_cache):
    from conftest import cli, make_video

    video = make_video(tmp_path / "v.avi", seconds=1.0)
    assert cli("run", tiny_folder, video, "--prompt", "melting:b", "--out", tmp_path / "r").returncode == 0
    pair = ["--positive", "Butter melting in a hot pan", "--negative", "A cold block of butter"]
    first = cli("select", tmp_path / "r", *pair, torch_free=True)
    assert first.returncode == 0 and "embedded 2 new sentences" in first.stderr, first.stderr
    again = cli("select", tmp_path / "r", *pair, torch_free=True)
    assert again.returncode == 0 and "embedded" not in again.stderr
    assert "2 sentences from the sentence cache" in again.stderr and again.stdout == first.stdout
    rescored = cli("rescore", tmp_path / "r", *pair, "--out", tmp_path / "b", torch_free=True)
    assert rescored.returncode == 0 and "embedded" not in rescored.stderr, rescored.stderr
    # warm, the prompt lab needs neither the text tower's runtime nor the frame path's libraries (start-up time)
    code = f"""
import sys
from cookstate.cli import main
assert main({["select", str(tmp_path / "r"), *pair]!r}) == 0
print(sorted(m for m in ("onnxruntime", "cv2", "PIL") if m in sys.modules))
"""
    light = run_torch_free(code)
    assert light.returncode == 0 and light.stdout.strip().endswith("[]"), light.stdout + light.stderr


def test_a_progress_bar_with_an_eta_on_a_terminal_and_none_elsewhere(tiny_folder, fresh_cache):
    import fcntl
    import os
    import pty
    import struct
    import termios

    code = f"""
from cookstate.runtime.towers.scoring import TextSide
TextSide.open({str(tiny_folder)!r}, threads=1).embed_sentences([f"A pot on the stove, {{i}}" for i in range(80)])
"""
    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 120, 0, 0))  # a terminal's size (tqdm's width)
    process = subprocess.Popen([sys.executable, "-c", code], stderr=follower, stdout=subprocess.DEVNULL)
    os.close(follower)
    shown = b""
    while True:
        try:
            chunk = os.read(leader, 4096)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        shown += chunk
    assert process.wait(timeout=120) == 0
    os.close(leader)
    text = shown.decode("utf-8", "replace")
    assert "cookstate: text tower" in text and "80/80" in text and "sentences/s" in text, text
    assert "<" in text  # tqdm's elapsed<remaining: the ETA
    piped = subprocess.run(
        [sys.executable, "-c", code.replace("{i}", "{i} again")], capture_output=True, text=True, timeout=120
    )
    assert piped.returncode == 0 and "text tower" not in piped.stderr  # a log file gets no bar


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.dictionaries(
        st.text(min_size=1, max_size=80), st.lists(st.floats(-1, 1, width=32), min_size=4, max_size=4), max_size=30
    )
)
def test_any_sentence_text_round_trips_through_the_cache_file(tmp_path, rows):
    """Quotes, NULs, emoji, lone surrogates aside (check_text refuses those before the cache), any key."""
    rows = {k: v for k, v in rows.items() if k.encode("utf-8", "surrogatepass").decode("utf-8", "ignore") == k}
    folder = tmp_path / f"c{abs(hash(tuple(rows)))}"
    SentenceCache(folder, dim=4).store("tower", [(k, 3, np.array(v, np.float32)) for k, v in rows.items()])
    found = SentenceCache(folder, dim=4).lookup("tower", [*rows, "never stored"])
    assert set(found) == set(rows)
    for key, vector in rows.items():
        assert found[key][0] == 3 and found[key][1].tolist() == np.array(vector, np.float32).tolist()
