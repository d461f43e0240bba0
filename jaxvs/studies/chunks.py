"""A study's folder: its chunk files (paths, checksums, atomic write and checked read, set
aside), ``study_config.json`` (the config checksum, the saved config and its checks on
resume) and the folder's preparation by process 0 (lock, marker, finished chunks).

With ``out_dir`` (a folder of its own, locked while the study runs: a second writer is
refused, naming the holder; :func:`jaxvs._io.acquire_lock`), each finished chunk is written
atomically to ``out_dir/chunks/`` (npz) next to ``out_dir/study_config.json``, with the
SHA-256 checksum of the study config and of its own contents; a resume loads the finished
chunks (after checking that the saved config equals the current one) and runs only the rest,
so an interrupted study (Ctrl-C, crash, ``max_chunks``) completes to the same result as an
uninterrupted one. A chunk file that cannot be read, does not hold its runs or fails its
checksums (values changed after it was written, another study's chunk) is set aside (renamed
``*.corrupt``, never deleted) with a :class:`~jaxvs.errors.StudyWarning` naming it, and its
runs are computed again. Only the process that writes (process 0; the driver of an executor)
calls these.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import warnings
from pathlib import Path

import numpy as np

from .._checks import CHUNK_MAX, is_integer
from .._io import (_jsonable, acquire_lock, check_out_dir, code_identity, describe_code,
                   mark_folder, write_json, write_npz)
from ..errors import StudyError, StudyWarning
from ..sim.rollout import METRIC_NAMES
from .programs import numerics


def check_chunk(chunk):
    if not is_integer(chunk) or chunk < 1:
        raise StudyError(f"chunk (runs per chunk) must be an integer >= 1, got {chunk!r}")
    if chunk > CHUNK_MAX:
        raise StudyError(f"chunk (runs per chunk) must be at most {CHUNK_MAX}, got {chunk}")


def chunk_path(out_dir, c):
    return Path(out_dir) / "chunks" / f"chunk_{c:06d}.npz"


CHUNK_NAME = re.compile(r"chunk_(\d{6,})\.npz")


def config_checksum(config) -> str:
    """SHA-256 (hex) of a study config as it is saved (canonical JSON: sorted keys, no
    spaces); every chunk file records it."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def chunk_checksum(config_sum, arrays) -> str:
    """SHA-256 (hex) of a chunk's arrays (``{name: array}``: each name, dtype, shape and the
    bytes, in name order) after the config checksum ``config_sum``."""
    h = hashlib.sha256(config_sum.encode())
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"\0{k}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def write_chunk(path, idx, res, config_sum):
    """A chunk file: ``indices``, the metrics, ``config_checksum`` (the study's) and
    ``checksum`` (of the rest, :func:`chunk_checksum`)."""
    arrays = {"indices": idx, **res}
    if os.path.islink(path.parent):  # (refused when the study started: no link is followed)
        raise OSError(f"{path.parent} is a symbolic link; jaxvs writes no chunk file through "
                      f"a link: replace it by the folder itself")
    write_npz(path, **arrays, config_checksum=np.array(config_sum),
              checksum=np.array(chunk_checksum(config_sum, arrays)))


def read_chunk(path, idx, config_sum):
    """The metrics of a chunk file, or raise ``ValueError`` saying why it cannot be used."""
    try:
        with np.load(path, allow_pickle=False) as z:
            files = set(z.files)
            res = {k: np.asarray(z[k]) for k in files}
    except Exception as exc:  # noqa: BLE001 (truncated, empty, random bytes, bad CRC, ...)
        text = str(exc) or type(exc).__name__
        raise ValueError(f"not a readable npz file: {type(exc).__name__}: {text}") from exc
    missing = sorted({"indices", "obstacle_r", *METRIC_NAMES} - files)
    if missing:
        raise ValueError(f"lacks {', '.join(missing)}")
    if not np.array_equal(res["indices"], idx):
        raise ValueError(f"does not hold runs {idx[0]}-{idx[-1]}")
    if "checksum" not in res or "config_checksum" not in res:
        raise ValueError("carries no checksum (written before chunk files had one), so its "
                         "values cannot be checked")
    stored, cfg = str(res.pop("checksum")), str(res.pop("config_checksum"))
    if cfg != config_sum:
        raise ValueError("belongs to another study: its config checksum is not that of "
                         "study_config.json")
    bad = sorted(k for k, v in res.items() if v.shape != idx.shape)
    if bad:
        raise ValueError(f"{', '.join(bad)} not of shape {idx.shape}")
    if chunk_checksum(config_sum, res) != stored:
        raise ValueError("its values do not match its checksum (the file was changed after "
                         "it was written)")
    del res["indices"]
    return res


def set_aside_file(path):
    """Rename ``path`` to ``path.corrupt`` (``.corrupt.1``, ... if taken); return the name."""
    new = path.with_name(path.name + ".corrupt")
    k = 0
    while new.exists():
        k += 1
        new = path.with_name(f"{path.name}.corrupt.{k}")
    os.replace(path, new)
    return new


def _config_diff(saved, config):
    return sorted(k for k in set(saved) | set(config) if saved.get(k) != config.get(k))


def saved_config(config, n_runs, chunk):
    """The config a study saves as ``study_config.json`` (and compares on resume):
    ``config`` with ``n_runs``, ``chunk``, :func:`numerics` and ``code`` (the jaxvs version
    and the SHA-256 of its source, :func:`jaxvs._io.code_identity`), as JSON stores it."""
    return _jsonable({**(config or {}), "n_runs": n_runs, "chunk": chunk,
                      "numerics": numerics(), "code": code_identity()})


def _chunk_entries(out_dir):
    """The entries ``chunks/chunk_NNNNNN.npz`` of ``out_dir`` (sorted); raises
    :class:`~jaxvs.StudyError` when ``chunks`` is not a folder (a file, a link) or an entry is not
    a regular file (a folder, a link): jaxvs reads, moves and deletes only its own chunk
    files, and nothing has been touched."""
    chunks = Path(out_dir) / "chunks"
    if not os.path.lexists(chunks):
        return []
    if chunks.is_symlink() or not chunks.is_dir():
        kind = "a symbolic link" if chunks.is_symlink() else "not a folder"
        raise StudyError(f"{out_dir}: {chunks} is {kind}; jaxvs keeps its chunk files in a "
                         f"folder chunks/ of its own: move it away, or give another --out "
                         f"(nothing was changed)")
    existing = sorted(p for p in chunks.iterdir() if CHUNK_NAME.fullmatch(p.name))
    for p in existing:
        if p.is_symlink() or not p.is_file():
            kind = ("a symbolic link" if p.is_symlink() else
                    "a folder" if p.is_dir() else "not a regular file")
            raise StudyError(f"{out_dir}: {p} is {kind}, not a chunk file; jaxvs reads, "
                             f"moves and deletes only the chunk files it wrote: move it out "
                             f"of {chunks}, or give another --out (nothing was changed)")
    return existing


def _embedded_config_sums(existing):
    """``{path: the config checksum a chunk file records}`` of the readable chunk files."""
    sums = {}
    for p in existing:
        try:
            with np.load(p, allow_pickle=False) as z:
                if "config_checksum" in z.files:
                    sums[p] = str(z["config_checksum"])
        except Exception:  # noqa: BLE001 (unreadable: set aside on resume, if it comes to it)
            continue
    return sums


def _resume_refused(out_dir, saved, config):
    """The message of a resume whose saved config differs from ``config``."""
    diff = _config_diff(saved, config)
    codes = (describe_code(saved.get("code")), describe_code(config.get("code")))
    if diff == ["code"]:
        return (f"cannot resume in {out_dir}: its chunks were computed by {codes[0]}, this is "
                f"{codes[1]}; a study is never continued by other code (its runs would mix "
                f"two versions): rerun with --overwrite (overwrite=True) to start over, give "
                f"another --out, or resume with the code that made it")
    if "code" in diff:
        return (f"cannot resume in {out_dir}: the saved study config differs in {diff} (its "
                f"chunks were computed by {codes[0]}, this is {codes[1]}: a study is never "
                f"continued by other code); rerun with --overwrite (overwrite=True) to start "
                f"over, or give another --out")
    hint = (" (the results were computed with other numerics: platform, device kind or "
            "jaxlib; mixing them would not be bitwise reproducible)"
            if diff == ["numerics"] else "")
    return (f"cannot resume in {out_dir}: the saved study config differs in {diff}{hint}; "
            f"use the same settings or another --out")


def check_saved_study(out_dir, config, *, resume=False, overwrite=False):
    """What the folder ``out_dir`` holds, checked against a study of ``config``
    (:func:`saved_config`) before anything runs; raises :class:`~jaxvs.StudyError`: a ``chunks``
    entry that is not a regular file; with ``resume`` a ``study_config.json`` that differs
    (named keys; another jaxvs version or source named with both), or one that is
    unreadable or missing while no chunk file records this study's config checksum; without
    ``resume`` or ``overwrite`` chunk files of an earlier study. Returns ``(the chunk files,
    whether they are resumed, why study_config.json is written again or None)``: an
    unreadable or missing ``study_config.json`` is rebuilt from ``config`` when chunk files
    record its checksum (they were made by this very config)."""
    out_dir = Path(out_dir)
    cfg_path = out_dir / "study_config.json"
    existing = _chunk_entries(out_dir)
    if resume and (cfg_path.exists() or existing):
        problem = None
        if not cfg_path.exists():
            problem = "there is no study_config.json"
        else:
            try:
                saved = json.loads(cfg_path.read_text())
            except (OSError, ValueError) as exc:
                problem = f"{cfg_path} is unreadable ({exc})"
            else:
                if not isinstance(saved, dict):
                    problem = f"{cfg_path} holds no study config (a JSON {type(saved).__name__})"
        if problem is None:
            if saved != config:
                raise StudyError(_resume_refused(out_dir, saved, config))
            return existing, True, None
        sums = _embedded_config_sums(existing)
        mine = sum(v == config_checksum(config) for v in sums.values())
        if mine:
            return existing, True, (f"{problem}; the config checksum recorded in {mine} of "
                                    f"its {len(existing)} chunk files is this study's, so "
                                    f"they were made by this very config: writing "
                                    f"study_config.json again from it")
        raise StudyError(f"cannot resume in {out_dir}: {problem}, and none of its "
                         f"{len(existing)} chunk files records the checksum of this study's "
                         f"config ({len(sums)} readable), so they cannot be matched to this "
                         f"study: rerun with the very options (and jaxvs) that made them, "
                         f"which rebuilds study_config.json from them; or --overwrite to "
                         f"start over; or use another --out")
    if existing and not overwrite:
        raise StudyError(f"{out_dir} already holds {len(existing)} chunk files of a "
                         f"study; pass resume=True (--resume) to continue it or "
                         f"overwrite=True (--overwrite) to start over")
    return existing, False, None


def _delete_chunks(out_dir, existing):
    """``--overwrite``: delete the chunk files ``existing`` (regular files, checked by
    :func:`_chunk_entries`) and say so; a deletion that fails raises :class:`~jaxvs.StudyError`
    saying how many were deleted."""
    for k, p in enumerate(existing):
        try:
            p.unlink()
        except OSError as exc:
            raise StudyError(f"overwrite (--overwrite) in {out_dir}: deleted {k} of the "
                             f"{len(existing)} chunk files of the earlier study, then could "
                             f"not delete {p.name} ({exc.strerror or exc}); the earlier study "
                             f"is no longer whole: fix this and rerun with --overwrite") from exc
    if existing:
        warnings.warn(f"overwrite (--overwrite): deleted the {len(existing)} chunk files of "
                      f"the earlier study in {out_dir / 'chunks'}", StudyWarning, stacklevel=5)


def prepare_out_dir(out_dir, config, n_runs, chunk, resume, overwrite, held):
    """Process 0: check, lock and mark the folder (the lock's key is appended to ``held``),
    write or check ``study_config.json`` (:func:`check_saved_study`), load the finished
    chunks. Returns ``(info, arrays)``: ``info = {"done": [chunk, ...], "set_aside":
    [...]}`` and ``arrays = {"<chunk>/<metric>": values}``."""
    out_dir = check_out_dir(out_dir, "out_dir")
    held.append(acquire_lock(out_dir, "out_dir", take_over=resume or overwrite))
    mark_folder(out_dir, "out_dir")
    cfg_path = out_dir / "study_config.json"
    existing, resumed, rebuilt = check_saved_study(out_dir, config, resume=resume,
                                                   overwrite=overwrite)
    if rebuilt:
        warnings.warn(f"resume in {out_dir}: {rebuilt}", StudyWarning, stacklevel=4)
    done, set_aside, arrays = [], [], {}
    n_chunks = -(-n_runs // chunk)
    if resumed:
        config_sum = config_checksum(config)
        for path in existing:
            c = int(CHUNK_NAME.fullmatch(path.name).group(1))
            idx = np.arange(c * chunk, min((c + 1) * chunk, n_runs))
            try:
                if c >= n_chunks:
                    raise ValueError(f"is not a chunk of this study (it has {n_chunks})")
                res = read_chunk(path, idx, config_sum)
            except ValueError as exc:
                moved = set_aside_file(path)
                runs = [int(idx[0]), int(idx[-1])] if idx.size else None
                note = {"file": str(path), "moved_to": str(moved), "reason": str(exc),
                        "runs": runs}
                set_aside.append(note)
                again = (f"computing its runs {idx[0]}-{idx[-1]} again" if idx.size
                         else "it holds no run of this study")
                warnings.warn(f"chunk file {path} cannot be used ({exc}); moved it to "
                              f"{moved.name} and {again}", StudyWarning, stacklevel=4)
                continue
            done.append(c)
            arrays.update({f"{c}/{k}": v for k, v in res.items()})
    else:
        _delete_chunks(out_dir, existing)
    write_json(cfg_path, config)
    return {"done": done, "set_aside": set_aside}, arrays
