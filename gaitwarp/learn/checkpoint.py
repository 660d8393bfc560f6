"""Checkpoint files: atomic writes, loads that name the bad file, and finding the newest one in a folder.

A checkpoint is a plain dict of tensors, numbers, strings and nested dicts/lists/tuples of those
(``state_dict()`` outputs), written with :func:`torch.save`. :func:`save_checkpoint` writes to a temporary
file in the destination folder, fsyncs it and renames it over the destination
(:func:`gaitwarp.files.write_atomically`), so a crash or a full disk mid-write leaves the previous checkpoint
intact instead of a truncated one.
"""

from __future__ import annotations

import os
import pathlib
import re
from typing import Any

import torch

from ..files import write_atomically

__all__ = ["CheckpointError", "latest_checkpoint", "load_checkpoint", "save_checkpoint"]


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, unreadable or not a checkpoint; the message names the file."""


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> pathlib.Path:
    """Write ``payload`` to ``path`` atomically.

    With :func:`gaitwarp.files.write_atomically`: a hidden temporary file beside ``path``, fsynced and renamed
    over it. On any error the temporary file is removed and the error re-raised; an existing ``path`` is then
    untouched.

    Args:
        path: Destination file; missing parent folders are created.
        payload: The dict to save (see the module docstring for what it may hold).

    Returns:
        The destination path.
    """
    if not isinstance(payload, dict):
        raise TypeError(f"checkpoint payload must be a dict, got {type(payload).__name__}")
    return write_atomically(path, lambda f: torch.save(payload, f))


def load_checkpoint(
    path: str | os.PathLike, *, map_location: str | torch.device | None = "cpu", weights_only: bool = True
) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Args:
        path: The checkpoint file.
        map_location: Where tensors are put (as :func:`torch.load`); ``"cpu"`` by default so a GPU
            checkpoint opens anywhere. Modules then move their state with ``load_state_dict``.
        weights_only: Use torch's restricted unpickler (tensors, numbers, strings, containers only). Pass
            False only for trusted files that hold other Python objects.

    Returns:
        The saved dict.

    Raises:
        CheckpointError: The file does not exist, cannot be read, is truncated/corrupt, or does not hold
            a dict. The message names the file and the underlying error.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=weights_only)
    except Exception as e:  # torch raises RuntimeError, EOFError, UnpicklingError, ... for bad files
        hint = ""
        if weights_only and "weights_only" in str(e):
            hint = " (it holds objects the restricted unpickler refuses; pass weights_only=False if trusted)"
        raise CheckpointError(
            f"cannot read checkpoint {path}: {type(e).__name__}: {e}{hint}. "
            "The file is corrupt, truncated or not a torch checkpoint."
        ) from e
    if not isinstance(payload, dict):
        raise CheckpointError(f"checkpoint {path} holds a {type(payload).__name__}, expected a dict")
    return payload


def latest_checkpoint(folder: str | os.PathLike, pattern: str = "*.pt") -> pathlib.Path | None:
    """The newest checkpoint in ``folder`` among the files matching ``pattern``.

    "Newest" is the largest iteration number, read as the last group of digits in the file name
    (``model_000120.pt`` -> 120); files without digits rank by modification time below all numbered ones.
    Hidden files (temporary files of :func:`save_checkpoint`) are skipped.

    Args:
        folder: Folder to search (not recursive).
        pattern: Glob pattern of checkpoint file names.

    Returns:
        The path, or None if the folder is missing or holds no match.
    """
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        return None
    candidates = [p for p in folder.glob(pattern) if p.is_file() and not p.name.startswith(".")]
    if not candidates:
        return None

    def rank(p: pathlib.Path) -> tuple[int, float]:
        """(has number, number or mtime): numbered files first by number, then unnumbered by mtime."""
        digits = re.findall(r"\d+", p.stem)
        return (1, float(digits[-1])) if digits else (0, p.stat().st_mtime)

    return max(candidates, key=rank)
