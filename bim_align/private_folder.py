"""Folders only this user can write: where a planted file would be loaded as code (compiled kernels)
or read back as a result (task results), nobody else may put one."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from bim_align.errors import InputError


class UnsafeFolderError(InputError):
    """A cache or result folder that another user could write (or swap) is refused."""


def private_folder(path: str | Path, check_parent: bool = False) -> Path:
    """Create ``path`` (mode 0700) if needed and make sure only this user can write it.

    An existing folder of ours that is group/world accessible is narrowed to 0700. With
    ``check_parent`` the parent must not let other users rename the folder away and plant another
    (writable by others without the sticky bit, as /tmp has). Raises ``UnsafeFolderError`` for a
    symlink, a non-folder, a folder owned by someone else, or such a parent.
    """
    p = Path(path).absolute()
    p.parent.mkdir(parents=True, exist_ok=True)
    try:
        p.mkdir(mode=0o700)
    except FileExistsError:
        pass
    st = os.lstat(p)
    if stat.S_ISLNK(st.st_mode) or not stat.S_ISDIR(st.st_mode):
        raise UnsafeFolderError(f"{p} is a symlink or not a folder; remove it or point the setting elsewhere")
    if st.st_uid != os.geteuid():
        raise UnsafeFolderError(
            f"{p} belongs to user id {st.st_uid}, not to this user ({os.geteuid()}); use a folder of your own"
        )
    if stat.S_IMODE(st.st_mode) & 0o077:
        os.chmod(p, 0o700)
    if check_parent:
        parent = os.stat(p.parent)
        if stat.S_IMODE(parent.st_mode) & 0o022 and not parent.st_mode & stat.S_ISVTX:
            raise UnsafeFolderError(
                f"{p.parent} can be written by other users (mode "
                f"{stat.S_IMODE(parent.st_mode):o}), so {p.name} could be swapped; "
                "use a folder under a private parent"
            )
    return p


def owned_private_file(path: str | Path) -> bool:
    """True when ``path`` is a regular file (not a symlink) of this user that nobody else can write."""
    try:
        st = os.lstat(path)
    except OSError:
        return False
    return stat.S_ISREG(st.st_mode) and st.st_uid == os.geteuid() and not stat.S_IMODE(st.st_mode) & 0o022
