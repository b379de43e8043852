"""Zenoh user/password credentials of the robot link, generated on first start under ``DREAMCTL_HOME``.

Layout (directory mode 0700, files 0600)::

    <home>/zenoh/
        users.txt        the dictionary: one ``user:password`` line per identity (listeners read it)
        gateway.json     {"user": "gateway", "password": "..."}  (what the gateway presents)
        robot.json       {"user": "robot", ...}                   (the robot, sim or real)
        operator.json    {"user": "operator", ...}                (e-stop and reset CLIs)

Identities (:data:`IDENTITIES`) and what each may put on ``dreamctl/robot/{id}/*`` is decided by
the ACLs in ``services.robot_gateway.zenoh_io``: only ``gateway`` puts ``cmd``/``task``, only
``robot`` puts ``state``, ``operator`` (and the gateway) put ``estop``, ``operator`` puts
``reset`` and ``start``. Passwords are 32 bytes from :mod:`secrets` (URL-safe base64).

Every process that ``dreamctl up`` starts reads the same directory (``up`` creates it before
starting any of them); a process started alone creates it itself, under a file lock, so two
processes starting at once agree on one set. Files readable by group or others are refused, as
ssh refuses a private key.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import secrets
import stat
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

from protos.errors import InvalidInput

__all__ = [
    "DICTIONARY_FILE",
    "IDENTITIES",
    "PASSWORD_BYTES",
    "Credentials",
    "Identity",
    "dictionary_users",
    "ensure_credentials",
    "zenoh_credentials_dir",
]

Identity = Literal["gateway", "robot", "operator"]
"""A Zenoh user of the robot link."""
IDENTITIES: tuple[Identity, ...] = get_args(Identity)
"""Every identity, in the order of the dictionary file."""
PASSWORD_BYTES = 32
"""Random bytes per password (256 bits; ``secrets.token_urlsafe``)."""
DICTIONARY_FILE = "users.txt"
"""Name of the ``user:password`` dictionary in the credentials directory."""
_DIR_MODE, _FILE_MODE = 0o700, 0o600


def zenoh_credentials_dir(home: Path) -> Path:
    """The default credentials directory of a ``DREAMCTL_HOME``: ``<home>/zenoh``."""
    return home / "zenoh"


@dataclass(frozen=True)
class Credentials:
    """One credentials directory.

    Attributes:
        root: The directory.
        passwords: Password by identity.
    """

    root: Path
    passwords: dict[str, str]

    @property
    def dictionary(self) -> Path:
        """The ``user:password`` dictionary file that listeners check connecting peers against."""
        return self.root / DICTIONARY_FILE

    def password(self, identity: Identity) -> str:
        """The password of ``identity``."""
        return self.passwords[identity]


@contextlib.contextmanager
def _locked(root: Path) -> Iterator[None]:
    with open(root / ".lock", "a") as lock:
        os.chmod(lock.name, _FILE_MODE)
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _check_private(path: Path) -> None:
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise InvalidInput(
            "zenoh_credentials", f"{path} is accessible by group or others (mode {mode:o}); chmod go= it"
        )


def _write_private(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, _FILE_MODE)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(tmp, _FILE_MODE)
    os.replace(tmp, path)


def _read_identity(path: Path) -> str | None:
    if not path.exists():
        return None
    _check_private(path)
    try:
        data = json.loads(path.read_text())
        password = data["password"]
    except (ValueError, KeyError, TypeError):
        raise InvalidInput("zenoh_credentials", f"{path} is not a credential file") from None
    if not isinstance(password, str) or not password or ":" in password:
        raise InvalidInput("zenoh_credentials", f"{path}: password must be a non-empty string without ':'")
    return password


def ensure_credentials(root: Path) -> Credentials:
    """Load the credentials in ``root``, creating any identity (and the dictionary) that is missing.

    Idempotent and safe against concurrent callers (an exclusive lock on ``root/.lock``); the
    dictionary is rewritten from the identity files whenever one was created.

    Raises:
        InvalidInput: A file is readable by group/others, or malformed (``zenoh_credentials``).
    """
    root = root.expanduser()
    root.mkdir(parents=True, exist_ok=True, mode=_DIR_MODE)
    os.chmod(root, _DIR_MODE)
    with _locked(root):
        passwords: dict[str, str] = {}
        created = False
        for identity in IDENTITIES:
            path = root / f"{identity}.json"
            password = _read_identity(path)
            if password is None:
                password = secrets.token_urlsafe(PASSWORD_BYTES)
                _write_private(path, json.dumps({"user": identity, "password": password}) + "\n")
                created = True
            passwords[identity] = password
        dictionary = root / DICTIONARY_FILE
        if created or not dictionary.exists():
            _write_private(dictionary, "".join(f"{u}:{p}\n" for u, p in passwords.items()))
        _check_private(dictionary)
    return Credentials(root, passwords)


def dictionary_users(path: Path) -> list[str]:
    """The user names of a ``user:password`` dictionary file (blank lines skipped).

    Raises:
        InvalidInput: A line without ``:`` (``zenoh_dictionary``).
    """
    users = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        user, sep, _ = line.partition(":")
        if not sep or not user:
            raise InvalidInput("zenoh_dictionary", f"{path}:{n} is not a user:password line")
        users.append(user)
    return users
