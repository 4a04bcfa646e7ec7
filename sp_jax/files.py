"""Output folders: written atomically, with the usual umask permissions, never over anything the command did not make.

`atomic_folder(path)` builds a folder under a temporary sibling name and renames it into place when complete, so a
killed write never leaves a half-written folder. `check_output_folder` is the rule every command that writes a folder
follows: the folder must be new, empty, or an earlier output of the same kind (replaced only with `--overwrite`), and
it is never an input, a parent of one or a folder inside one.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from sp_jax.errors import UserError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _apply_umask(root: Path) -> None:
    """mkdtemp makes 0700 folders; give `root` and everything under it the modes an ordinary mkdir/open would."""
    mask = _umask()
    dir_mode, file_mode = 0o777 & ~mask, 0o666 & ~mask
    os.chmod(root, dir_mode)
    for folder, dirs, files in os.walk(root):
        for d in dirs:
            os.chmod(os.path.join(folder, d), dir_mode)
        for f in files:
            os.chmod(os.path.join(folder, f), file_mode)


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary sibling folder; on success it replaces `path` (the old folder is removed only after)."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
    try:
        yield tmp
        _apply_umask(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if target.exists():
        old = target.parent / f".{target.name}.old-{os.getpid()}"
        os.replace(target, old)
    os.replace(tmp, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _within(a: Path, b: Path) -> bool:
    """`a` is `b` or lies inside it (both resolved)."""
    return a == b or b in a.parents


def check_output_folder(
    out: str | os.PathLike,
    flag: str,
    kind: str,
    is_earlier_output: Callable[[Path], bool],
    overwrite: bool,
    inputs: Sequence[str | os.PathLike] = (),
) -> None:
    """Raise UserError unless `out` may be written: it does not exist, is an empty folder, or is an earlier output of
    this `kind` (`is_earlier_output(out)`) and `overwrite` is set. It may never be one of `inputs`, hold one, or lie
    inside one (a temporary sibling would then be written into the input)."""
    out = Path(out)
    resolved = out.resolve()
    for given in inputs:
        source = Path(given).resolve()
        if _within(source, resolved):
            what = "is" if source == resolved else "holds"
            raise UserError(f"{flag} {out}: {what} the input {given}; write the output to a new folder")
        if _within(resolved, source):
            raise UserError(f"{flag} {out}: lies inside the input {given}; write the output to a new folder")
    if not out.exists():
        return
    if not out.is_dir():
        raise UserError(f"{flag} {out}: exists and is not a folder")
    if not any(out.iterdir()):
        return
    if not is_earlier_output(out):
        raise UserError(
            f"{flag} {out}: folder is not empty and is not an earlier {kind}; nothing is deleted: choose a new or "
            "empty folder"
        )
    if not overwrite:
        raise UserError(
            f"{flag} {out}: holds an earlier {kind}; pass --overwrite to replace it, or choose a new folder"
        )
