"""Checkpoints: safetensors for the tensors, a JSON header in the safetensors metadata.

Loading never executes code (no pickle), checks the header against the expected task and
every tensor's shape against the networks it is loaded into, and fails with a
``CheckpointError`` that names the mismatch. Writes are atomic: a temporary file in the
same directory, fsync, then rename, so a crash mid-save leaves the previous file intact.
"""
from __future__ import annotations

import json
import os
import tempfile
from glob import escape as glob_escape
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from safetensors import SafetensorError

if TYPE_CHECKING:
    import torch
# torch itself is imported where tensors are written or read: a header alone (``sero demo``,
# ``sero report``) is read without loading it.

FORMAT_VERSION = 1
_HEADER_KEY = "sero"


class CheckpointError(ValueError):
    """A checkpoint that is missing, damaged, or made for something else."""


@dataclass
class CheckpointHeader:
    """What a checkpoint is for; stored as JSON beside the tensors."""

    task: str
    obs_size: int
    action_size: int
    hidden_size: int
    dropout_p: float
    mc_samples: int
    training_steps: int = 0
    """Environment steps of the training phase behind this policy."""
    updates: int = 0
    """Gradient updates done by the learner saved here."""
    method: str = "sac"
    learner_config: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)
    """Counters of whoever saved it (retraining steps, episode counts, ...)."""
    format_version: int = FORMAT_VERSION
    versions: dict = field(default_factory=dict)


def _library_versions() -> dict:
    import safetensors
    import torch

    return {"torch": torch.__version__, "numpy": np.__version__, "safetensors": safetensors.__version__}


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()
"""The process's umask, read once at import (reading it means setting it, not thread-safe)."""


def save_checkpoint(path: str | os.PathLike, header: CheckpointHeader,
                    tensors: dict[str, torch.Tensor]) -> Path:
    """Write ``tensors`` and ``header`` to ``path`` atomically."""
    from safetensors.torch import save

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header.versions = _library_versions()
    data = save({name: t.detach().contiguous().cpu() for name, t in tensors.items()},
                metadata={_HEADER_KEY: json.dumps(asdict(header))})
    return write_atomically(path, data)


def write_atomically(path: str | os.PathLike, data: bytes) -> Path:
    """``data`` into ``path``: whole or not at all (a temporary file beside it, renamed over
    it once on disk), so a crash or a full disk never leaves a truncated file where the last
    good one was. The file gets the mode of any file the user writes (umask)."""
    path = Path(path)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)   # mkstemp's 0600 would hide a shipped checkpoint from others
        with os.fdopen(fd, "wb") as tmp:
            tmp.write(data)
            tmp.flush()
            os.fsync(tmp.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    # The rename is durable only once the directory entry is on disk.
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Temporary files that ``save_checkpoint`` left beside ``path`` when the process died
    between creating and renaming them (kill -9 or power loss mid-save). They are never a
    checkpoint: the file at ``path`` is the last complete save."""
    path = Path(path)
    if not path.parent.is_dir():
        return []
    return sorted(path.parent.glob(f".{glob_escape(path.name)}.*.tmp"))


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Delete ``stale_temporaries(path)`` (call it before anyone saves to ``path`` again);
    returns the files removed."""
    removed = []
    for tmp in stale_temporaries(path):
        try:
            tmp.unlink()
            removed.append(tmp)
        except FileNotFoundError:
            pass
    return removed


def read_header(path: str | os.PathLike, task: str | None = None) -> CheckpointHeader:
    """The header alone (cheap: reads the safetensors preamble); ``task`` (if given) must match
    the header's, else a ``CheckpointError`` names both."""
    header = _parse_header(_read_metadata(Path(path)), Path(path))
    if task is not None and header.task != task:
        raise CheckpointError(f"{path}: checkpoint is for task '{header.task}', not '{task}'")
    return header


def unwritable(path: Path) -> str | None:
    """Why ``path`` cannot be written as a file, else None: checked before the work whose
    result goes there (a calibration, a node's saves). Missing folders are fine (saves make them)."""
    path = Path(path)
    if path.is_dir():
        return "is a directory"
    existing = next(parent for parent in path.absolute().parents if parent.exists())
    if not existing.is_dir():
        return f"{existing} is not a directory"
    if path.exists() and not os.access(path, os.W_OK):   # written over in place (render)
        return f"{path} is not writable"
    # A save is a temporary file in the folder, renamed over the file (write_atomically).
    if not os.access(existing, os.W_OK | os.X_OK):
        return f"{existing} is not writable"
    return None


def load_checkpoint(path: str | os.PathLike, task: str | None = None) -> tuple[CheckpointHeader, dict[str, torch.Tensor]]:
    """Header and tensors of a checkpoint; ``task`` (if given) must match the header's."""
    path = Path(path)
    header = read_header(path, task)
    from safetensors.torch import load_file

    try:
        tensors = load_file(path)
    except (SafetensorError, OSError, ValueError) as error:
        raise CheckpointError(f"{path}: damaged checkpoint ({error})") from error
    # What acting reads: a NaN weight would reach the actuators as a NaN command. (The learning
    # state is checked where it is loaded: Agent.load_learning_state.)
    acting = {name: t for name, t in tensors.items() if name.startswith(("policy.", "policy_org.")) or name == "sigma_max"}
    check_finite(path, acting, "a diverged or damaged save")
    return header, tensors


def non_finite_names(tensors: dict[str, torch.Tensor]) -> list[str]:
    """The names of the floating-point ``tensors`` that hold a NaN or inf, in their order."""
    import torch

    return [name for name, tensor in tensors.items()
            if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all())]


def check_finite(path: str | os.PathLike, tensors: dict[str, torch.Tensor], cause: str) -> None:
    """CheckpointError naming the first of ``tensors`` (of the file ``path``) that holds a NaN or inf."""
    import torch

    bad = non_finite_names(tensors)
    if bad:
        count = int((~torch.isfinite(tensors[bad[0]])).sum())
        raise CheckpointError(f"{path}: tensor '{bad[0]}' holds {count} non-finite values (NaN or inf): {cause}")


def _read_metadata(path: Path) -> dict:
    if path.is_dir():
        raise CheckpointError(f"{path} is a directory, not a checkpoint file (a .safetensors file)")
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    with path.open("rb") as f:
        preamble = f.read(8)
        if len(preamble) < 8:
            raise CheckpointError(f"{path}: truncated checkpoint ({len(preamble)} bytes)")
        header_size = int.from_bytes(preamble, "little")
        file_size = path.stat().st_size
        if header_size > file_size - 8:
            raise CheckpointError(f"{path}: truncated or not a safetensors file "
                                  f"(header of {header_size} bytes in a {file_size}-byte file)")
        raw = f.read(header_size)
    try:
        meta = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CheckpointError(f"{path}: not a safetensors file ({error})") from error
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path}: not a safetensors file (its header is not a JSON object)")
    metadata = meta.pop("__metadata__", None) or {}
    if not isinstance(metadata, dict):
        raise CheckpointError(f"{path}: not a safetensors file (__metadata__ is not a JSON object)")
    # The data section must be as long as the tensor table says, or the file was cut.
    data_end = 0
    for name, entry in meta.items():
        offsets = entry.get("data_offsets") if isinstance(entry, dict) else None
        if not (isinstance(offsets, list) and len(offsets) == 2 and all(isinstance(o, int) for o in offsets)):
            raise CheckpointError(f"{path}: not a safetensors file (bad table entry for '{name}')")
        data_end = max(data_end, offsets[1])
    if 8 + header_size + data_end > file_size:
        raise CheckpointError(f"{path}: truncated checkpoint ({file_size} bytes, "
                              f"{8 + header_size + data_end} expected)")
    return metadata


def _parse_header(metadata: dict, path: Path) -> CheckpointHeader:
    if _HEADER_KEY not in metadata:
        raise CheckpointError(f"{path}: not a sero_ros checkpoint (no '{_HEADER_KEY}' header)")
    try:
        fields = json.loads(metadata[_HEADER_KEY])
        header = CheckpointHeader(**fields)
    except (json.JSONDecodeError, TypeError) as error:
        raise CheckpointError(f"{path}: unreadable sero_ros header ({error})") from error
    if header.format_version != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format {header.format_version}, this sero_ros reads {FORMAT_VERSION}")
    for name, kinds in _HEADER_TYPES.items():
        value = getattr(header, name)
        if not isinstance(value, kinds) or isinstance(value, bool):
            raise CheckpointError(f"{path}: header field {name} is {value!r}, not "
                                  f"{' or '.join(kind.__name__ for kind in kinds)}")
    for name, low in (("obs_size", 1), ("action_size", 1), ("hidden_size", 1), ("mc_samples", 2),
                      ("training_steps", 0), ("updates", 0)):
        if getattr(header, name) < low:
            raise CheckpointError(f"{path}: header field {name} is {getattr(header, name)}, below {low}")
    if not 0.0 <= header.dropout_p < 1.0:
        raise CheckpointError(f"{path}: header field dropout_p is {header.dropout_p}, not in [0, 1)")
    return header


_HEADER_TYPES = {"task": (str,), "obs_size": (int,), "action_size": (int,), "hidden_size": (int,),
                 "dropout_p": (int, float), "mc_samples": (int,), "training_steps": (int,), "updates": (int,),
                 "method": (str,), "learner_config": (dict,), "extra": (dict,), "versions": (dict,)}
"""What a header's fields must hold: a hand-edited or foreign one is refused naming the field."""


def check_sizes(path: str | os.PathLike, header: CheckpointHeader, obs_size: int, action_size: int) -> None:
    """The header's observation/action sizes must be the task's."""
    for name, found, expected in (("obs_size", header.obs_size, obs_size),
                                  ("action_size", header.action_size, action_size)):
        if found != expected:
            raise CheckpointError(f"{path}: checkpoint has {name} {found}, task '{header.task}' needs {expected}")


def load_module_state(module: torch.nn.Module, tensors: dict[str, torch.Tensor], prefix: str,
                      path: str | os.PathLike) -> None:
    """Copy ``prefix.*`` tensors into ``module``; every name and shape must match."""
    expected = module.state_dict()
    found = {name[len(prefix) + 1:]: t for name, t in tensors.items() if name.startswith(prefix + ".")}
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    if missing or unexpected:
        raise CheckpointError(f"{path}: '{prefix}' tensors do not match the network "
                              f"(missing {missing}, unexpected {unexpected})")
    for name, tensor in expected.items():
        if found[name].shape != tensor.shape:
            raise CheckpointError(f"{path}: {prefix}.{name} has shape {tuple(found[name].shape)}, "
                                  f"the network needs {tuple(tensor.shape)}")
    module.load_state_dict(found)


def module_tensors(module: torch.nn.Module, prefix: str) -> dict[str, torch.Tensor]:
    return {f"{prefix}.{name}": t for name, t in module.state_dict().items()}
