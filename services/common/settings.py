"""Typed settings read from environment variables, and confinement of user-named paths.

Every service reads one settings object. The shared fields live in :class:`CommonSettings`
and always come from the same variables (``DREAMCTL_HOME``, ``REDIS_URL``, ...), whatever the
service; a service subclasses it with its own ``env_prefix`` for the fields only it has::

    from pydantic import Field
    from pydantic_settings import SettingsConfigDict

    from services.common.settings import CommonSettings, load_settings


    class PriorSettings(CommonSettings):
        \"\"\"Settings of the prior server; its own fields read ``DREAMCTL_PRIOR_*``.\"\"\"

        model_config = SettingsConfigDict(env_prefix="DREAMCTL_PRIOR_")

        guidance_scale: float = Field(default=2.5, gt=0)
        \"\"\"Classifier-free guidance scale (paper §III-B). Env ``DREAMCTL_PRIOR_GUIDANCE_SCALE``.\"\"\"


    settings = load_settings(PriorSettings)  # cached: one object per class and process

Shared fields carry an explicit ``validation_alias``, so the prefix does not apply to them. A
service that needs its own value for a shared field redeclares it with both names, most
specific first, and keeps the inherited validators::

        max_request_bytes: int = Field(
            default=64 * MIB,
            validation_alias=AliasChoices(
                "DREAMCTL_RETARGET_MAX_REQUEST_BYTES", "DREAMCTL_MAX_REQUEST_BYTES"
            ),
        )

An empty variable counts as unset (``REDIS_URL=`` means the embedded Redis). Invalid values
are refused at start-up, never clamped; inputs are hidden from the error text so a rejected
token is not echoed into logs.
"""

from __future__ import annotations

import functools
import glob
import re
from pathlib import Path
from typing import Annotated, Literal, TypeVar, overload

from pydantic import AliasChoices, Field, SecretStr, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from protos.errors import InvalidInput

__all__ = [
    "MIB",
    "MIN_TOKEN_LENGTH",
    "CommonSettings",
    "JobQueueSettings",
    "LogLevel",
    "clear_settings_cache",
    "load_settings",
    "public_path",
    "resolve_data_path",
    "resolve_data_paths",
]

MIB = 1024 * 1024
"""One mebibyte, for byte-size defaults."""

MIN_TOKEN_LENGTH = 16
"""Shortest accepted API token: 16 characters (~96 bits as URL-safe base64) resists guessing."""

LogLevel = Literal["DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"]
"""Names accepted for ``log_level`` (case-insensitive on input)."""

_S = TypeVar("_S", bound="CommonSettings")
_GLOB_CHARS = re.compile(r"[*?\[]")
_SPLIT_ROOTS = re.compile(r"[:,]")


def _absolute(path: Path) -> Path:
    """``~`` expanded, made absolute, ``..`` and symlinks resolved."""
    return path.expanduser().resolve()


class CommonSettings(BaseSettings):
    """Settings every service shares; subclass with an ``env_prefix`` for service fields."""

    model_config = SettingsConfigDict(
        env_prefix="DREAMCTL_",
        env_ignore_empty=True,
        extra="ignore",
        hide_input_in_errors=True,
        validate_by_name=True,
        validate_by_alias=True,
        validate_default=True,
        frozen=True,
    )

    home: Path = Field(default=Path("~/.dreamctl"), validation_alias=AliasChoices("DREAMCTL_HOME"))
    """Root of the artifact tree and default data root. Env ``DREAMCTL_HOME``; absolute after load."""

    redis_url: str | None = Field(default=None, validation_alias=AliasChoices("REDIS_URL"))
    """Redis to use for queues and job state; ``None`` starts an embedded one. Env ``REDIS_URL``."""

    api_token: SecretStr | None = Field(default=None, validation_alias=AliasChoices("DREAMCTL_API_TOKEN"))
    """Bearer token required on mutating HTTP methods; ``None`` leaves them open.
    Env ``DREAMCTL_API_TOKEN``; at least :data:`MIN_TOKEN_LENGTH` characters, no whitespace."""

    api_read_token: SecretStr | None = Field(
        default=None, validation_alias=AliasChoices("DREAMCTL_API_READ_TOKEN")
    )
    """Bearer token required on reads of artifacts and status (every ``/v1`` GET but a service's
    static descriptions; ``api_token`` is accepted too); ``None`` leaves reads open. ``/healthz``,
    ``/metrics``, ``/docs`` and ``/openapi.json`` stay open either way. Env
    ``DREAMCTL_API_READ_TOKEN``; the same rules as ``api_token``."""

    log_level: LogLevel = Field(default="INFO", validation_alias=AliasChoices("DREAMCTL_LOG_LEVEL"))
    """Root log level. Env ``DREAMCTL_LOG_LEVEL``."""

    max_request_bytes: int = Field(
        default=16 * MIB, gt=0, validation_alias=AliasChoices("DREAMCTL_MAX_REQUEST_BYTES")
    )
    """Largest accepted HTTP request body in bytes (larger ⇒ 413). Env ``DREAMCTL_MAX_REQUEST_BYTES``;
    16 MiB fits a few minutes of JSON motion; bulk data travels as files under the data roots."""

    data_roots: Annotated[list[Path], NoDecode] = Field(
        default_factory=list, validation_alias=AliasChoices("DREAMCTL_DATA_ROOTS")
    )
    """Directories services may read user-named inputs from. Env ``DREAMCTL_DATA_ROOTS``, colon- or
    comma-separated; empty ⇒ ``[home / "data"]``. Absolute and symlink-resolved after load."""

    @field_validator("home")
    @classmethod
    def _home_absolute(cls, value: Path) -> Path:
        return _absolute(value)

    @field_validator("redis_url")
    @classmethod
    def _redis_scheme(cls, value: str | None) -> str | None:
        if value is not None and not value.startswith(("redis://", "rediss://", "unix://")):
            raise ValueError("must start with redis://, rediss:// or unix://")
        return value

    @field_validator("api_token", "api_read_token")
    @classmethod
    def _token_strength(cls, value: SecretStr | None) -> SecretStr | None:
        if value is None:
            return None
        secret = value.get_secret_value()
        if len(secret) < MIN_TOKEN_LENGTH:
            raise ValueError(
                f"token is {len(secret)} characters, at least {MIN_TOKEN_LENGTH} are required "
                "(generate one with: python -c 'import secrets; print(secrets.token_urlsafe(32))')"
            )
        if any(ch.isspace() for ch in secret):
            raise ValueError("token must not contain whitespace")
        return value

    @field_validator("log_level", mode="before")
    @classmethod
    def _level_upper(cls, value: object) -> object:
        return value.strip().upper() if isinstance(value, str) else value

    @field_validator("data_roots", mode="before")
    @classmethod
    def _split_roots(cls, value: object) -> object:
        if isinstance(value, str):
            return [part.strip() for part in _SPLIT_ROOTS.split(value) if part.strip()]
        return value

    @field_validator("data_roots")
    @classmethod
    def _roots_absolute(cls, value: list[Path]) -> list[Path]:
        roots = [_absolute(root) for root in value]
        for root in roots:
            if root == Path(root.anchor):
                raise ValueError(f"{root} is the filesystem root, which would confine nothing")
        return list(dict.fromkeys(roots))

    @model_validator(mode="after")
    def _default_roots(self) -> CommonSettings:
        if not self.data_roots:
            object.__setattr__(self, "data_roots", [self.home / "data"])
        return self


class JobQueueSettings(CommonSettings):
    """The job-queue settings every service with a job stream shares (``queue.JobService``).

    A service's settings subclass this (with their own ``env_prefix``); a service whose jobs
    need another claim time overrides ``claim_idle_ms`` with its reason.
    """

    queue_prefix: str = Field(default="dreamctl", pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
    """Prefix of every Redis key of the service (tests use their own to share one server)."""
    claim_idle_ms: int = Field(default=60_000, ge=100)
    """A job whose worker stopped heartbeating this long is re-claimed by another worker (and
    resumes from what the last one stored), ms."""
    max_attempts: int = Field(default=3, ge=1, le=100)
    """Attempts per job before it is dead-lettered."""
    block_ms: int = Field(default=2000, ge=10, le=60_000)
    """How long a worker's read waits for a job, ms (also how quickly it notices a stop signal)."""


@functools.cache
def _load_cached(cls: type[CommonSettings]) -> CommonSettings:
    try:
        return cls()
    except ValidationError as exc:
        error = exc.errors()[0]
        where = ".".join(str(part) for part in error["loc"]) or cls.__name__
        field = cls.model_fields.get(where)
        if field is not None and field.validation_alias is None:  # name the variable, not the field
            where = f"{cls.model_config.get('env_prefix', '')}{where}".upper()
        raise InvalidInput(where, error["msg"].removeprefix("Value error, ")) from None


@overload
def load_settings() -> CommonSettings: ...
@overload
def load_settings(cls: type[_S]) -> _S: ...
def load_settings(cls: type[CommonSettings] = CommonSettings) -> CommonSettings:
    """Read settings of ``cls`` from the environment once per process and class.

    Args:
        cls: The settings class, :class:`CommonSettings` or a service's subclass.

    Returns:
        The cached instance (frozen; call :func:`clear_settings_cache` to re-read).

    Raises:
        InvalidInput: A variable is invalid; ``field`` names the variable, ``reason`` says why.
    """
    return _load_cached(cls)


def clear_settings_cache() -> None:
    """Forget cached settings so the next :func:`load_settings` re-reads the environment."""
    _load_cached.cache_clear()


def _split_glob(path: Path) -> tuple[Path, str]:
    """Split ``path`` into its literal prefix and the glob tail (``""`` when there is none)."""
    parts = path.parts
    for index, part in enumerate(parts):
        if _GLOB_CHARS.search(part):
            return Path(*parts[:index]), str(Path(*parts[index:]))
    return path, ""


def _confined(path: Path, roots: list[Path]) -> bool:
    return any(path.is_relative_to(root) for root in roots)


def _resolve(settings: CommonSettings, user_path: str, field: str) -> tuple[Path, str]:
    """Resolved, confined literal prefix of ``user_path`` and its glob tail.

    An OS error on the way (a name over the file system's 255-byte limit, a loop of symlinks)
    is bad input too: :class:`InvalidInput` naming ``field``, never a 500.
    """
    try:
        return _resolve_unchecked(settings, user_path, field)
    except OSError as exc:
        raise InvalidInput(field, f"{user_path[:80]!r} cannot be resolved ({exc.strerror})") from None


def _resolve_unchecked(settings: CommonSettings, user_path: str, field: str) -> tuple[Path, str]:
    if not user_path.strip():
        raise InvalidInput(field, "must be a non-empty path")
    if "\x00" in user_path:
        raise InvalidInput(field, "must not contain NUL characters")
    prefix, tail = _split_glob(Path(user_path).expanduser())
    if tail and ".." in Path(tail).parts:
        raise InvalidInput(field, "'..' is not allowed after a glob character")
    roots = settings.data_roots
    if prefix.is_absolute():
        resolved = prefix.resolve()
    else:
        candidates = [(root / prefix).resolve() for root in roots]
        existing = [c for c in candidates if c.exists() and _confined(c, roots)]
        resolved = (existing or candidates)[0]
    if not _confined(resolved, roots):
        shown = ", ".join(str(root) for root in roots)
        raise InvalidInput(field, f"{user_path!r} lies outside the data roots ({shown})")
    return resolved, tail


def resolve_data_path(settings: CommonSettings, user_path: str, field: str) -> Path:
    """Resolve a user-named input path and check it lies under one of the data roots.

    Relative paths are taken relative to the first data root that holds their literal prefix
    (else the first root). ``~`` is expanded, ``..`` and symlinks are resolved before the check.
    A glob pattern is allowed: its literal prefix (the parts before the first ``*?[``) is
    resolved and checked, and its tail may not contain ``..``. A match of a pattern can still be
    a symlink pointing outside; :func:`resolve_data_paths` expands and checks every match.

    Args:
        settings: Supplies ``data_roots``.
        user_path: The path or glob pattern as the user wrote it.
        field: Name of the input field, for the error.

    Returns:
        The absolute, resolved path; for a pattern, the resolved prefix joined with the tail.

    Raises:
        InvalidInput: The path is empty, malformed, or escapes every data root.
    """
    prefix, tail = _resolve(settings, user_path, field)
    return prefix / tail if tail else prefix


def resolve_data_paths(settings: CommonSettings, user_path: str, field: str) -> list[Path]:
    """Resolve a path or glob pattern to the sorted, resolved paths it names, all confined.

    Args:
        settings: Supplies ``data_roots``.
        user_path: A path or glob pattern (``**`` recurses).
        field: Name of the input field, for the error.

    Returns:
        The matches, resolved; empty when a pattern matches nothing.

    Raises:
        InvalidInput: As :func:`resolve_data_path`; or a match resolves (via a symlink) outside
            every data root; or a plain path does not exist.
    """
    prefix, tail = _resolve(settings, user_path, field)
    if not tail:
        if not prefix.exists():
            raise InvalidInput(field, f"{user_path!r} does not exist")
        return [prefix]
    try:
        found = glob.glob(tail, root_dir=prefix, recursive=True)
        matches = sorted({(prefix / match).resolve() for match in found})
    except OSError as exc:
        raise InvalidInput(field, f"{user_path[:80]!r} cannot be expanded ({exc.strerror})") from None
    for match in matches:
        if not _confined(match, settings.data_roots):
            raise InvalidInput(field, f"{user_path!r} matches {match}, outside the data roots")
    return matches


def public_path(settings: CommonSettings, path: Path | str) -> str:
    """How an API response names a server-side file: never by its absolute path.

    Args:
        settings: Supplies ``home`` and ``data_roots``.
        path: A file or directory on the server.

    Returns:
        The POSIX path relative to a data root holding it (as requests name inputs), else
        relative to ``DREAMCTL_HOME`` (``datasets/<id>``, ``policies/<id>/policy.pt.json``), else
        the bare file name.
    """
    resolved = _absolute(Path(path))
    for root in settings.data_roots:
        if resolved.is_relative_to(root):
            return resolved.relative_to(root).as_posix() or "."
    if resolved.is_relative_to(settings.home):
        return resolved.relative_to(settings.home).as_posix() or "."
    return resolved.name
