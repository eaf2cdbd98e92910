"""Checkpoint directories and the state that goes into them, for every backbone.

A checkpoint is a directory ``RUN/checkpoints/step-NNNNNNNNN``, written by
:func:`write_checkpoint_dir`: a function fills a temporary directory (the backbone's files, which
its own module describes, and the run layer's ``run.json``), a manifest of every file's SHA-256 is
written last, and the directory is renamed into place. A process killed while writing leaves only
a temporary directory, which is ignored and cleaned up; the newest :data:`KEEP` checkpoints are
kept, and :func:`latest_checkpoint` skips (and names) one that fails its manifest.

The rest is the state a checkpoint needs from outside the learner, in JSON-able values and arrays
(no pickle): the global numpy and Python RNGs (:func:`global_rng_state`) and torch's; an env's
state is its family's (:meth:`necsa.experiments.envs.EnvFamily.state`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import random
import re
import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from necsa.io import open_regular, read_text, synced_write

__all__ = [
    "CHECKPOINT_VERSION",
    "KEEP",
    "MANIFEST",
    "bitgen_state",
    "check_checkpoint",
    "global_rng_state",
    "CheckpointUnreadable",
    "checkpoint_dirs",
    "latest_checkpoint",
    "load_npz",
    "load_torch",
    "remove_checkpoints",
    "set_global_rng_state",
    "set_torch_rng_state",
    "torch_rng_state",
    "write_checkpoint_dir",
]

log = logging.getLogger(__name__)  # under "necsa": the CLI shows it, a Python caller configures logging

CHECKPOINT_VERSION = 1


# ----------------------------------------------------------------------------------------- RNGs
def bitgen_state(gen: np.random.Generator) -> dict:
    """The state of a numpy Generator's bit generator (JSON-able)."""
    return gen.bit_generator.state


# ----------------------------------------------------------------------------------------- RNGs
def global_rng_state() -> dict[str, Any]:
    name, keys, pos, has_gauss, gauss = np.random.get_state()  # noqa: NPY002 (SB3 uses the global RNG)
    py = random.getstate()
    return {
        "numpy": [name, keys.tolist(), int(pos), int(has_gauss), float(gauss)],
        "python": [py[0], list(py[1]), py[2]],
    }


def set_global_rng_state(state: dict[str, Any]) -> None:
    name, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, gauss))  # noqa: NPY002
    v, internal, g = state["python"]
    random.setstate((v, tuple(internal), g))


def torch_rng_state(device) -> dict[str, Any]:
    """torch's generator states for a checkpoint: the CPU generator's, and on a CUDA ``device`` every
    CUDA device's (``cuda_rng``), so that a run on a GPU resumes with the same random draws."""
    import torch

    out: dict[str, Any] = {"torch_rng": torch.get_rng_state()}
    if getattr(device, "type", device) == "cuda":
        out["cuda_rng"] = torch.cuda.get_rng_state_all()
    return out


def set_torch_rng_state(blob: dict[str, Any], device) -> None:
    """Restore :func:`torch_rng_state` (the CUDA states only where the run is on CUDA again)."""
    import torch

    torch.set_rng_state(blob["torch_rng"])
    if "cuda_rng" in blob and getattr(device, "type", device) == "cuda":
        torch.cuda.set_rng_state_all(blob["cuda_rng"])


# ----------------------------------------------------------------------------------------- files
MANIFEST = "manifest.json"
KEEP = 2  # checkpoints kept: when the newest fails its check, the run resumes from the one before


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open_regular(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


_STEP_DIR = re.compile(r"step-(\d{1,16})")  # what write_checkpoint_dir names a checkpoint
_TMP_DIR = re.compile(r"\.tmp-[A-Za-z0-9_]{1,64}")  # what it names a checkpoint being written (mkdtemp's)


def _own_entries(root: Path) -> tuple[list[tuple[int, Path]], list[Path]]:
    """The checkpoints under ``root`` (real directories named ``step-N``), sorted by their step as a
    number, and the leftovers of killed writes (``.tmp-*`` directories). Nothing else in ``root`` is
    the package's: a symbolic link, a file or a directory of another name is never listed."""
    steps, tmps = [], []
    if not root.is_dir():
        return steps, tmps
    for p in root.iterdir():
        if p.is_symlink() or not p.is_dir():
            continue
        if m := _STEP_DIR.fullmatch(p.name):
            steps.append((int(m.group(1)), p))
        elif _TMP_DIR.fullmatch(p.name):
            tmps.append(p)
    return sorted(steps), tmps


def checkpoint_dirs(run_dir: str | os.PathLike) -> list[Path]:
    """A run's checkpoint directories, oldest first by step (``step-999999999`` before ``step-1000000000``)."""
    return [p for _, p in _own_entries(Path(run_dir) / "checkpoints")[0]]


def write_checkpoint_dir(run_dir: Path, step: int, write) -> Path:
    """Atomically create ``RUN/checkpoints/step-NNNNNNNNN``: ``write(tmp)`` fills a temporary
    directory, a manifest of every file's SHA-256 is written last, and the directory is renamed.
    The newest :data:`KEEP` checkpoints are kept; older ones and leftovers of killed writes go.

    ``checkpoints`` may be a symbolic link (moved to a bigger disk): only the package's own entries
    in it (:func:`checkpoint_dirs`, ``.tmp-*``) are ever deleted, whatever else its target holds.
    """
    root = run_dir / "checkpoints"
    if root.is_symlink() and not root.is_dir():
        raise ValueError(f"{root} is a link to {os.readlink(root)}, which is not a directory: fix or remove the link")
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step-{step:09d}"
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=root))
    try:
        write(tmp)
        files = {p.relative_to(tmp).as_posix(): _sha256(p) for p in sorted(tmp.rglob("*")) if p.is_file()}
        synced_write(tmp / MANIFEST, json.dumps({"files": files}, indent=1))
        if final.is_symlink() or (final.exists() and not final.is_dir()):
            raise ValueError(f"{final} is not a checkpoint directory of this package: remove it")
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    steps, tmps = _own_entries(root)
    keep = {p for _, p in steps[-KEEP:]} | {final}
    for old in [p for _, p in steps if p not in keep] + tmps:
        shutil.rmtree(old, ignore_errors=True)
    return final


def remove_checkpoints(run_dir: Path) -> None:
    """A finished run's cleanup: its checkpoints and leftovers go, then ``checkpoints`` itself if
    nothing else is in it (a symbolic link is removed, its target and the target's other entries
    stay)."""
    root = run_dir / "checkpoints"
    steps, tmps = _own_entries(root)
    for old in [p for _, p in steps] + tmps:
        shutil.rmtree(old, ignore_errors=True)
    if root.is_symlink():
        root.unlink()
    elif root.is_dir():
        with contextlib.suppress(OSError):  # not empty: another program's files stay, with the directory
            root.rmdir()


class CheckpointUnreadable(ValueError):
    """A checkpoint that passed its manifest check but cannot be loaded into this run (its files are not
    what this package saves, or do not fit the run's model); ``checkpoint`` is its directory."""

    def __init__(self, checkpoint: Path, why: str) -> None:
        super().__init__(f"checkpoint {checkpoint.name} of {checkpoint.parent.parent} cannot be loaded: {why}")
        self.checkpoint, self.why = checkpoint, why


def load_npz(path: Path) -> dict[str, np.ndarray]:
    """The arrays of a checkpoint's ``.npz`` (no pickle), read only from a regular file."""
    try:
        with open_regular(path, "rb") as fh, np.load(fh, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as e:
        raise CheckpointUnreadable(path.parent, f"{path.name}: {str(e).splitlines()[0][:200]}") from None


def load_torch(path: Path, map_location: Any = None) -> Any:
    """A checkpoint's ``model.pt`` (``torch.load(weights_only=True)``: tensors and plain values only,
    so no code in it runs), read only from a regular file. Anything else is
    :class:`CheckpointUnreadable`, never torch's own advice to load it unsafely."""
    import pickle

    import torch

    try:
        with open_regular(path, "rb") as f:
            return torch.load(f, weights_only=True, map_location=map_location)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile):
        why = f"{path.name} holds something other than the tensors and plain values this package saves, or is damaged"
        raise CheckpointUnreadable(path.parent, why + " (it was not loaded)") from None


def check_checkpoint(path: Path) -> str | None:
    """Why a checkpoint directory cannot be trusted (a file missing, added or changed since it was
    written), or None if every file matches its manifest. Checkpoints written before manifests
    existed pass when their ``state.json`` is there."""
    manifest = path / MANIFEST
    if not manifest.exists():
        return None if (path / "state.json").exists() else "incomplete: no manifest and no state.json"
    try:
        files = json.loads(read_text(manifest))["files"]
        if not isinstance(files, dict):
            raise TypeError
    except (OSError, ValueError, KeyError, TypeError):
        return f"{MANIFEST} is unreadable"
    present = {p.relative_to(path).as_posix() for p in path.rglob("*") if p.is_file()} - {MANIFEST}
    if set(files) != present:
        missing, extra = sorted(set(files) - present), sorted(present - set(files))
        return "files " + ", ".join([*(f"{m} missing" for m in missing), *(f"{e} unexpected" for e in extra)])
    for name, digest in files.items():
        if _sha256(path / name) != digest:
            return f"{name} does not match its SHA-256 (changed or damaged since it was written)"
    return None


def latest_checkpoint(run_dir: str | os.PathLike, unreadable: dict[str, str] | None = None) -> Path | None:
    """The newest checkpoint of a run directory that passes :func:`check_checkpoint`, or None if there is none.

    A newer checkpoint that fails its check is named in a warning (logger ``necsa``), and the one before is used. If
    checkpoints exist but none passes, that is an error (resuming from step 0 would hide it).
    ``unreadable`` maps the names of checkpoints already found not to load to why (they fail the same way).
    """
    root = Path(run_dir) / "checkpoints"
    found = checkpoint_dirs(run_dir)[::-1]
    failed = [(p.name, (unreadable or {})[p.name]) for p in found if p.name in (unreadable or {})]
    found = [p for p in found if p.name not in (unreadable or {})]
    for p in found:
        if not (p / MANIFEST).exists() and not (p / "state.json").exists():
            continue  # never completed (written before manifests existed, and killed): not a checkpoint
        why = check_checkpoint(p)
        if why is None:
            for bad, reason in failed:
                log.warning("checkpoint %s failed its check (%s): resuming from %s", bad, reason, p.name)
            return p
        failed.append((p.name, why))
    if failed:
        raise ValueError(
            f"{run_dir}: no checkpoint passes its check ({'; '.join(f'{n}: {w}' for n, w in failed)}); "
            f"remove {root} to start the run again from step 0"
        )
    return None
