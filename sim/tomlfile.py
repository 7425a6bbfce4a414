"""Reading a TOML configuration file (scene, campaign, a campaign's base scene) with guards.

One reader for every configuration file, so that each gets the same checks before any TOML
is parsed: the path is a regular file (a FIFO or device would be read without end), at most
:data:`MAX_TOML_BYTES` long, UTF-8, and valid TOML that is not nested so deeply that the
parser recurses out of stack. Each failure raises the caller's error class with a message
that names the file and what is allowed.
"""

from __future__ import annotations

import os
import stat
import tomllib
from pathlib import Path

__all__ = ["MAX_TOML_BYTES", "file_kind", "read_toml_file"]

#: Largest configuration file read [bytes]; a scene or campaign is a few kB of TOML.
MAX_TOML_BYTES = 16 * 2**20


def file_kind(mode: int) -> str:
    """What a ``stat`` mode is, for messages ("a directory", "a FIFO", ...)."""
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def read_toml_file(path: str | Path, *, noun: str, error: type[Exception], prefix: str = "",
                   max_bytes: int = MAX_TOML_BYTES) -> dict:
    """Read and parse one TOML file, or raise ``error`` naming it.

    Parameters
    ----------
    path : str or pathlib.Path
    noun : str
        What the file is, in messages ("scene", "campaign", "base scene").
    error : type of Exception
        Raised on every failure (e.g. :class:`sim.scene.SceneError`).
    prefix : str, optional
        Put before the path in messages (e.g. the campaign file and key that named it).
    max_bytes : int, optional
        Longest file accepted [bytes].

    Returns
    -------
    dict
        The TOML document.
    """
    path = Path(path)
    where = f"{prefix}{path}"
    unreadable = f"cannot read {noun} file ({{}}); allowed: a readable UTF-8 TOML file"
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise error(f"{where}: {noun} file not found") from None
    except (OSError, ValueError) as err:  # ValueError: NUL byte in the path
        raise error(f"{where}: {unreadable.format(err)}") from None
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{where}: the {noun} path is {file_kind(st.st_mode)}; allowed: a regular TOML file")
    if st.st_size > max_bytes:
        raise error(f"{where}: {noun} file of {st.st_size} bytes; allowed: at most {max_bytes} bytes "
                    f"(a {noun} is a few kB of TOML)")
    try:
        with open(path, "rb") as fh:
            raw = fh.read(max_bytes + 1)
    except FileNotFoundError:  # removed since the stat
        raise error(f"{where}: {noun} file not found") from None
    except OSError as err:
        raise error(f"{where}: {unreadable.format(err)}") from None
    if len(raw) > max_bytes:  # grown since the stat
        raise error(f"{where}: {noun} file longer than {max_bytes} bytes; allowed: at most {max_bytes} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise error(f"{where}: {unreadable.format(err)}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise error(f"{where}: not valid TOML ({err})") from None
    except RecursionError:
        raise error(f"{where}: not valid TOML (nested too deeply)") from None
