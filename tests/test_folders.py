"""Study folders whose results stay true (docs/bad_inputs.md, "Study folders: whose they are,
which code wrote them"): a folder records the code that wrote it and a resume refuses other
code; jaxvs writes only into folders that are new, empty or marked as its own (by the
command that made them); no symbolic link is followed out of ``--out``; ``--overwrite``
says what it deletes; a truncated ``study_config.json`` does not strand its chunks.

The studies here are tiny (0.05 s runs of the paper scenario, 16 runs in chunks of 8: one
compiled program for the module); the script cases refuse before anything is simulated
(the tripwire of tests/helpers.py).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from helpers import ROOT, run_script, set_tripwire

import jaxvs
from jaxvs import _io, studies

N, CHUNK = 16, 8


def build():
    return studies.constant_build(jaxvs.paper_scenario(duration=0.05))


def study(out, **kw):
    return studies.run_study(build(), N, chunk=CHUNK, config={"study": "tiny"}, out_dir=out,
                             progress=False, **kw)


@pytest.fixture(scope="module")
def full():
    """The uninterrupted study, no folder."""
    return studies.run_study(build(), N, chunk=CHUNK, config={"study": "tiny"},
                             progress=False)


@pytest.fixture
def tripwire(monkeypatch):
    set_tripwire(monkeypatch)


@pytest.fixture
def _restore(monkeypatch):
    """A script's start() sets XLA_FLAGS and the warning format; undo both."""
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
    monkeypatch.setattr(warnings, "formatwarning", warnings.formatwarning)


def assert_same(a, b):
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def marked(folder, command):
    """A folder as ``command`` leaves it (its marker, no lock held)."""
    Path(folder).mkdir(parents=True, exist_ok=True)
    _io.mark_folder(folder, command=command)
    return Path(folder)


# --- which code wrote a study -------------------------------------------------------------

def test_the_source_fingerprint_changes_with_any_module(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "a.py").write_text("x = 1\n")
    (pkg / "sub" / "b.py").write_text("y = 2\n")
    (pkg / "notes.txt").write_text("not source")
    first = _io.source_fingerprint(pkg)
    assert re.fullmatch(r"[0-9a-f]{64}", first)
    (pkg / "notes.txt").write_text("changed")  # not a module: the same
    assert _io.source_fingerprint(pkg) == first
    (pkg / "sub" / "b.py").write_text("y = 3\n")
    edited = _io.source_fingerprint(pkg)
    assert edited != first
    (pkg / "sub" / "b.py").rename(pkg / "sub" / "c.py")  # same bytes, another module
    assert _io.source_fingerprint(pkg) not in (first, edited)
    own = _io.code_identity()
    assert own == {"jaxvs": jaxvs.__version__,
                   "source_sha256": _io.source_fingerprint(Path(_io.__file__).parent)}


@pytest.mark.slow
def test_a_resume_with_other_code_is_refused_naming_both(full, tmp_path, monkeypatch):
    """A study interrupted, then resumed by another jaxvs source: refused, naming both
    (version and short fingerprint); --overwrite starts over with the new code."""
    out = tmp_path / "study"
    study(out, max_chunks=1)
    saved = json.loads((out / "study_config.json").read_text())
    assert saved["code"] == _io.code_identity()
    chunk0 = (out / "chunks" / "chunk_000000.npz").read_bytes()
    old = saved["code"]["source_sha256"]
    new = "f" * 64
    monkeypatch.setattr(_io, "_own_fingerprint", lambda: new)
    msg = (f"cannot resume in {out}: its chunks were computed by jaxvs {jaxvs.__version__} "
           f"(source {old[:12]}), this is jaxvs {jaxvs.__version__} (source {new[:12]}); a "
           f"study is never continued by other code (its runs would mix two versions): "
           f"rerun with --overwrite (overwrite=True) to start over, give another --out, or "
           f"resume with the code that made it")
    with pytest.raises(studies.StudyError, match=f"^{re.escape(msg)}$"):
        study(out, resume=True)
    mixed = (f"cannot resume in {out}: the saved study config differs in ['code', 'study'] "
             f"(its chunks were computed by jaxvs {jaxvs.__version__} (source {old[:12]}), "
             f"this is jaxvs {jaxvs.__version__} (source {new[:12]}): a study is never "
             f"continued by other code); rerun with --overwrite (overwrite=True) to start "
             f"over, or give another --out")
    with pytest.raises(studies.StudyError, match=f"^{re.escape(mixed)}$"):
        studies.run_study(build(), N, chunk=CHUNK, config={"study": "other"}, out_dir=out,
                          resume=True, progress=False)
    assert (out / "chunks" / "chunk_000000.npz").read_bytes() == chunk0  # untouched
    with pytest.warns(studies.StudyWarning, match=r"deleted the 1 chunk files"):
        done = study(out, overwrite=True)
    assert done.complete and done.chunks_loaded == 0
    assert_same(full.metrics, done.metrics)
    assert json.loads((out / "study_config.json").read_text())["code"]["source_sha256"] == new


@pytest.mark.slow
def test_a_script_resumed_by_an_edited_jaxvs_is_refused(tmp_path):
    """As the issue found it: monte_carlo.py interrupted (--max-chunks 1), then resumed by a
    copy of jaxvs whose ISE is multiplied by 1.5: exit 2 naming both sources, the chunk kept
    (before: exit 0, runs 0-7 of the old code and 8-15 of the new). Both run as a user runs
    them, in a process of their own (this one has x64 on)."""
    out = tmp_path / "mc"
    copy = tmp_path / "edited" / "jaxvs"
    shutil.copytree(ROOT / "jaxvs", copy, ignore=shutil.ignore_patterns("__pycache__"))
    rollout = copy / "sim" / "rollout.py"
    text = rollout.read_text()
    assert "max_err=max_err, **acc)" in text
    rollout.write_text(text.replace("max_err=max_err, **acc)",
                                    "max_err=max_err, **{**acc, 'ise': 1.5 * acc['ise']})"))

    def run(package, *extra):
        env = dict(os.environ, PYTHONPATH=str(package), JAX_PLATFORMS="cpu")
        env.pop("XLA_FLAGS", None)
        return subprocess.run(
            [sys.executable, str(ROOT / "sweeps" / "monte_carlo.py"), "--host-devices", "1",
             "--runs", "16", "--chunk", "8", "--duration", "0.05", "--check-step", "0",
             "--worst", "0", "--no-progress", "--no-plots", "--out", str(out), *extra],
            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)

    first = run(ROOT, "--max-chunks", "1")
    assert first.returncode == 3, first.stderr[-3000:]
    chunk0 = (out / "chunks" / "chunk_000000.npz").read_bytes()
    again = run(copy.parent, "--resume")
    assert again.returncode == 2, again.stderr[-3000:]
    old, new = _io.source_fingerprint(ROOT / "jaxvs"), _io.source_fingerprint(copy)
    assert old != new
    assert again.stderr.strip().splitlines()[-1] == (
        f"error: cannot resume in {out}: its chunks were computed by jaxvs {jaxvs.__version__} "
        f"(source {old[:12]}), this is jaxvs {jaxvs.__version__} (source {new[:12]}); a study "
        f"is never continued by other code (its runs would mix two versions): rerun with "
        f"--overwrite (overwrite=True) to start over, give another --out, or resume with the "
        f"code that made it")
    assert sorted(p.name for p in (out / "chunks").iterdir()) == ["chunk_000000.npz"]
    assert (out / "chunks" / "chunk_000000.npz").read_bytes() == chunk0


# --- whose folder it is ---------------------------------------------------------------------

def test_a_new_folder_gets_the_marker_of_the_command_that_made_it(tmp_path):
    lib = tmp_path / "lib"
    _io.check_out_dir(lib, "out_dir")
    _io.mark_folder(lib, "out_dir")
    rec = _io.read_marker(lib)
    assert rec["command"] == "run_study" and rec["jaxvs"] == jaxvs.__version__
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT[\d:]+Z", rec["created"])
    script = marked(tmp_path / "mc", "monte_carlo")
    assert _io.read_marker(script)["command"] == "monte_carlo"
    # a folder of its own command, or (the library's study, command None) of any command
    assert _io.check_out_dir(script, command="monte_carlo") == script
    assert _io.check_out_dir(script, "out_dir") == script
    # a lone lock file (a command that stopped before it marked the folder) is empty
    lone = tmp_path / "lone"
    lone.mkdir()
    (lone / _io.LOCK_NAME).write_text("")
    assert _io.check_out_dir(lone, command="tune_gains") == lone


@pytest.mark.parametrize("kind", ["user's runs.csv and summary.json", "an empty lock file",
                                  "an earlier jaxvs's study"])
def test_a_folder_with_files_but_no_marker_is_refused(tmp_path, kind):
    """Files without the marker are never taken for jaxvs's, whatever their names (before: a
    user's runs.csv and summary.json were overwritten; any file named .jaxvs-lock turned the
    check off, thesis.tex beside it accepted)."""
    out = tmp_path / "out"
    out.mkdir()
    if kind == "an empty lock file":
        (out / _io.LOCK_NAME).write_text("")
        (out / "thesis.tex").write_text("mine")
        msg = (f"out_dir {out}: holds files that no jaxvs command writes (thesis.tex); results "
               f"go into a folder of their own: give a new or empty folder")
    else:
        (out / "runs.csv").write_text("mine")
        (out / "summary.json").write_text("{}")
        shown = "runs.csv, summary.json"
        if kind == "an earlier jaxvs's study":
            (out / _io.LOCK_NAME).write_text("")
            (out / "chunks").mkdir()
            (out / "chunks" / "chunk_000000.npz").write_bytes(b"x")
            (out / "study_config.json").write_text("{}")
            shown = "chunks/, runs.csv, study_config.json, summary.json"
        msg = (f"out_dir {out}: holds files ({shown}) but no .jaxvs-folder.json, the marker of "
               f"a folder jaxvs made, so jaxvs does not write into it (your own files, or a "
               f"folder of an earlier jaxvs, which wrote no marker: its study cannot be "
               f"resumed by this one); give a new or empty folder, or move these files out")
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    with pytest.raises(studies.StudyError, match=f"^{re.escape(msg)}$"):
        study(out)
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


@pytest.mark.parametrize("content", ["", "{", '{"jaxvs": "0.1.0"}', "[1]"])
def test_a_marker_that_is_not_one_is_refused(tmp_path, content):
    out = tmp_path / "out"
    out.mkdir()
    (out / _io.MARKER_NAME).write_text(content)
    with pytest.raises(studies.StudyError,
                       match=rf"^out_dir {re.escape(str(out))}: \.jaxvs-folder\.json is not "
                             rf"the marker of a jaxvs folder \(JSON with a \"command\"\); "):
        _io.check_out_dir(out, "out_dir")


def test_the_tuner_refuses_a_monte_carlo_folder(tmp_path, capsys, tripwire, _restore):
    """tune_gains.py --out a finished Monte Carlo folder: refused naming monte_carlo, its
    summary.json kept (before: replaced)."""
    mc = marked(tmp_path / "mc", "monte_carlo")
    (mc / "summary.json").write_text('{"study": "monte carlo"}')
    # --horizon 0.0015 is refused after the folder: the folder must be refused first
    assert run_script("tune_gains", ["--out", str(mc), "--horizon", "0.0015"]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"error: --out {mc}: a folder made by monte_carlo (jaxvs {jaxvs.__version__}), not by "
        f"tune_gains; the results of tune_gains go into a folder of their own: give a new or "
        f"empty folder")
    assert (mc / "summary.json").read_text() == '{"study": "monte carlo"}'
    # and a script's folder is marked with its name
    new = tmp_path / "tune"
    assert run_script("tune_gains", ["--out", str(new), "--horizon", "0.0015"]) == 2
    assert _io.read_marker(new)["command"] == "tune_gains"


# --- no link is followed out of --out -------------------------------------------------------

def test_a_lock_file_that_is_a_link_is_refused_and_its_target_kept(tmp_path):
    """OUT/.jaxvs-lock -> victim.txt (before: the victim truncated to 0 bytes)."""
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    out = tmp_path / "out"
    out.mkdir()
    (out / _io.LOCK_NAME).symlink_to(victim)
    with pytest.raises(studies.StudyError,
                       match=rf"^out_dir {re.escape(str(out))}: \.jaxvs-lock is a symbolic "
                             rf"link \(to {re.escape(str(victim))}\); jaxvs follows no link "
                             rf"out of its output folder: replace the link by the file or "
                             rf"folder itself, or give another out_dir$"):
        study(out)
    with pytest.raises(studies.StudyError, match=r"cannot create the lock file \.jaxvs-lock "
                                                 r".*it is a symbolic link"):
        _io.acquire_lock(out)  # the lock itself opens no link (O_NOFOLLOW)
    assert victim.read_text() == "precious"


@pytest.mark.slow
def test_a_chunks_folder_that_is_a_link_is_refused_before_overwrite_deletes(tmp_path):
    """OUT/chunks -> another study's chunks/, then --overwrite (before: the other study's
    chunk files deleted)."""
    out, other = tmp_path / "out", tmp_path / "other"
    study(other, max_chunks=2)
    kept = {p.name: p.read_bytes() for p in (other / "chunks").iterdir()}
    marked(out, "run_study")
    (out / "study_config.json").write_text("{}")
    (out / "chunks").symlink_to(other / "chunks")
    with pytest.raises(studies.StudyError, match=r"^out_dir .*: chunks is a symbolic link "
                                                 r"\(to .*other/chunks\); jaxvs follows no "
                                                 r"link out of its output folder"):
        study(out, overwrite=True)
    assert {p.name: p.read_bytes() for p in (other / "chunks").iterdir()} == kept


@pytest.mark.parametrize("name", ["summary.json", "chunks/chunk_000000.npz"])
def test_an_entry_that_is_a_link_is_refused(tmp_path, name):
    victim = tmp_path / "victim.npz"
    victim.write_bytes(b"precious")
    out = marked(tmp_path / "out", "run_study")
    (out / "chunks").mkdir()
    (out / name).symlink_to(victim)
    with pytest.raises(studies.StudyError, match=rf"^out_dir .*: {re.escape(name)} is a "
                                                 rf"symbolic link \(to .*victim\.npz\); "):
        study(out, resume=True)
    assert victim.read_bytes() == b"precious" and (out / name).is_symlink()


def test_an_atomic_write_replaces_no_link(tmp_path):
    victim = tmp_path / "victim.json"
    victim.write_text("precious")
    (tmp_path / "summary.json").symlink_to(victim)
    with pytest.raises(OSError, match=r"summary\.json is a symbolic link \(to .*victim\.json\); "
                                      r"jaxvs writes no file through a link"):
        _io.write_json(tmp_path / "summary.json", {"a": 1})
    assert victim.read_text() == "precious" and (tmp_path / "summary.json").is_symlink()


# --- --overwrite says what it does; a lost config does not strand the chunks ----------------

def test_overwrite_with_a_chunk_that_is_a_folder_deletes_nothing_and_says_so(
        tmp_path, capsys, tripwire, _restore):
    """A chunk entry that is a folder: --overwrite refuses before deleting anything (before:
    chunk 0 deleted, then "the finished chunks are kept in OUT")."""
    out = marked(tmp_path / "mc", "monte_carlo")
    (out / "chunks").mkdir()
    (out / "chunks" / "chunk_000000.npz").write_bytes(b"chunk 0")
    (out / "chunks" / "chunk_000001.npz").mkdir()
    assert run_script("monte_carlo", ["--host-devices", "1", "--duration", "0.05", "--out",
                                      str(out), "--overwrite"]) == 2
    chunks = out / "chunks"
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"error: {out}: {chunks / 'chunk_000001.npz'} is a folder, not a chunk file; jaxvs "
        f"reads, moves and deletes only the chunk files it wrote: move it out of {chunks}, or "
        f"give another --out (nothing was changed)")
    assert (chunks / "chunk_000000.npz").read_bytes() == b"chunk 0"


@pytest.mark.slow
def test_overwrite_says_what_it_deleted(full, tmp_path):
    out = tmp_path / "study"
    study(out, max_chunks=2)
    with pytest.warns(studies.StudyWarning,
                      match=rf"^overwrite \(--overwrite\): deleted the 2 chunk files of the "
                            rf"earlier study in {re.escape(str(out / 'chunks'))}$"):
        done = study(out, overwrite=True, max_chunks=0)
    assert not done.complete and not any((out / "chunks").iterdir())


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["truncated", "deleted"])
def test_a_lost_config_is_rebuilt_from_the_command_when_the_chunks_match(full, tmp_path,
                                                                         damage):
    """study_config.json truncated or deleted: a resume with the config the chunks record
    (their config checksum) writes it again and completes the study (before: refused, the
    chunks stranded); another config is refused, saying exactly how to recover."""
    out = tmp_path / "study"
    study(out, max_chunks=1)
    cfg = out / "study_config.json"
    good = cfg.read_text()
    if damage == "truncated":
        cfg.write_text(good[:20])
        problem = rf"{re.escape(str(cfg))} is unreadable \(.*\)"
    else:
        cfg.unlink()
        problem = "there is no study_config.json"
    with pytest.raises(studies.StudyError,
                       match=rf"^cannot resume in {re.escape(str(out))}: {problem}, and none "
                             rf"of its 1 chunk files records the checksum of this study's "
                             rf"config \(1 readable\), so they cannot be matched to this "
                             rf"study: rerun with the very options \(and jaxvs\) that made "
                             rf"them, which rebuilds study_config.json from them; or "
                             rf"--overwrite to start over; or use another --out$"):
        studies.run_study(build(), N, chunk=CHUNK, config={"study": "other"}, out_dir=out,
                          resume=True, progress=False)
    assert (out / "chunks" / "chunk_000000.npz").exists()
    with pytest.warns(studies.StudyWarning,
                      match=rf"^resume in {re.escape(str(out))}: {problem}; the config "
                            rf"checksum recorded in 1 of its 1 chunk files is this study's, "
                            rf"so they were made by this very config: writing "
                            rf"study_config.json again from it$"):
        done = study(out, resume=True)
    assert done.complete and done.chunks_loaded == 1 and done.chunks_run == 1
    assert_same(full.metrics, done.metrics)
    assert json.loads(cfg.read_text()) == json.loads(good)


def test_a_chunks_entry_that_is_not_a_folder_is_refused(tmp_path):
    out = marked(tmp_path / "out", "run_study")
    (out / "chunks").write_text("not a folder")
    with pytest.raises(studies.StudyError,
                       match=rf"^{re.escape(str(out))}: {re.escape(str(out / 'chunks'))} is not "
                             rf"a folder; jaxvs keeps its chunk files in a folder chunks/ of "
                             rf"its own: move it away, or give another --out \(nothing was "
                             rf"changed\)$"):
        study(out, overwrite=True)
    assert (out / "chunks").read_text() == "not a folder"


def test_a_failed_deletion_says_how_many_were_deleted(tmp_path, monkeypatch):
    out = tmp_path / "study"
    study(out, max_chunks=2)
    unlink = Path.unlink

    def refuse(self, *a, **kw):
        if self.name == "chunk_000001.npz":
            raise PermissionError(13, "Permission denied")
        return unlink(self, *a, **kw)

    monkeypatch.setattr(Path, "unlink", refuse)
    with pytest.raises(studies.StudyError,
                       match=rf"^overwrite \(--overwrite\) in {re.escape(str(out))}: deleted 1 "
                             rf"of the 2 chunk files of the earlier study, then could not delete "
                             rf"chunk_000001\.npz \(Permission denied\); the earlier study is "
                             rf"no longer whole: fix this and rerun with --overwrite$"):
        study(out, overwrite=True)
    assert sorted(p.name for p in (out / "chunks").iterdir()) == ["chunk_000001.npz"]
