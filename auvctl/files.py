"""Output files: written atomically (a reader never sees a half-written file, and a failed or
interrupted write leaves an existing file of that name as it was), and named from text that
may hold characters a file name should not (`safe_name`)."""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from collections.abc import Iterator
from hashlib import sha1
from pathlib import Path


def safe_name(text: str, *, keep: str = "._+-", tagged: bool = True) -> str:
    """``text`` usable in a file name: every character but the ASCII letters, the digits
    and those of ``keep`` becomes ``_``.

    Parameters
    ----------
    text : str
        A value, a key or a scenario name.
    keep : str
        The other characters kept as they are.
    tagged : bool
        Append ``-`` and a short hash of ``text`` when a character was replaced, so that
        two texts that sanitise alike stay apart (``[1,2]`` gives ``_1_2_-<hash>``).

    Returns
    -------
    str
        The name part; the same text always gives the same name (the study folders and
        the bench's replay cache are found again by it).
    """
    safe = re.sub(f"[^A-Za-z0-9{re.escape(keep)}]", "_", text)
    if tagged and safe != text:
        safe += "-" + sha1(text.encode()).hexdigest()[:6]
    return safe


@contextlib.contextmanager
def atomic_write(path: str | Path) -> Iterator[Path]:
    """A temporary file beside ``path`` to write; renamed over ``path`` when the block ends.

    The temporary file is in the destination folder (so the rename is atomic), synced to
    disk before the rename, and given the usual permissions (``0o666`` less the umask;
    ``mkstemp`` makes it private). When the block raises, anything at all (Ctrl-C too),
    the temporary file is removed and ``path`` is not touched.

    Parameters
    ----------
    path : str or Path
        Destination; its folder must exist.

    Yields
    ------
    Path
        The temporary file (created empty) to write to.

    Raises
    ------
    OSError
        The folder is not writable, the disk is full, ...
    """
    path = Path(path)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())  # the data is on disk before the rename makes it visible
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
