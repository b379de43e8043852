from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from pydantic import Field, SecretStr, ValidationError
from pydantic_settings import SettingsConfigDict

from protos.errors import InvalidInput
from services.common.settings import (
    MIB,
    CommonSettings,
    clear_settings_cache,
    load_settings,
    public_path,
    resolve_data_path,
    resolve_data_paths,
)

TOKEN = "0123456789abcdef-token"


@pytest.fixture(autouse=True)
def clean_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Iterator[None]:
    for name in list(os.environ):
        if name.startswith("DREAMCTL_") or name == "REDIS_URL":
            monkeypatch.delenv(name)
    monkeypatch.setenv("HOME", str(tmp_path / "user"))
    clear_settings_cache()
    yield
    clear_settings_cache()


class PriorSettings(CommonSettings):
    model_config = SettingsConfigDict(env_prefix="DREAMCTL_PRIOR_")

    steps: int = Field(default=50, gt=0)


def test_defaults(tmp_path: Path) -> None:
    settings = CommonSettings()
    home = (tmp_path / "user" / ".dreamctl").resolve()
    assert settings.home == home
    assert settings.data_roots == [home / "data"]
    assert settings.redis_url is None
    assert settings.api_token is None
    assert settings.log_level == "INFO"
    assert settings.max_request_bytes == 16 * MIB


def test_env_parsing(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("DREAMCTL_HOME", "relative/home")
    monkeypatch.setenv("REDIS_URL", "redis://redis:6379/0")
    monkeypatch.setenv("DREAMCTL_API_TOKEN", TOKEN)
    monkeypatch.setenv("DREAMCTL_LOG_LEVEL", "debug")
    monkeypatch.setenv("DREAMCTL_MAX_REQUEST_BYTES", "2048")
    monkeypatch.setenv("DREAMCTL_DATA_ROOTS", f"{tmp_path}/a:{tmp_path}/b, ~/c")
    settings = CommonSettings()
    assert settings.home == tmp_path.resolve() / "relative" / "home"
    assert settings.redis_url == "redis://redis:6379/0"
    assert settings.api_token is not None and settings.api_token.get_secret_value() == TOKEN
    assert TOKEN not in repr(settings)
    assert settings.log_level == "DEBUG"
    assert settings.max_request_bytes == 2048
    base = tmp_path.resolve()
    assert settings.data_roots == [base / "a", base / "b", base / "user" / "c"]


def test_empty_variable_counts_as_unset(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("REDIS_URL", "")
    monkeypatch.setenv("DREAMCTL_API_TOKEN", "")
    settings = CommonSettings()
    assert settings.redis_url is None and settings.api_token is None


def test_short_token_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DREAMCTL_API_TOKEN", "short-secret")
    with pytest.raises(ValidationError) as info:
        CommonSettings()
    assert "at least 16" in str(info.value)
    assert "short-secret" not in str(info.value)
    with pytest.raises(InvalidInput) as invalid:
        load_settings()
    assert invalid.value.field == "DREAMCTL_API_TOKEN"
    assert "at least 16" in invalid.value.reason
    assert "short-secret" not in str(invalid.value)


def test_token_with_whitespace_refused() -> None:
    with pytest.raises(ValidationError, match="whitespace"):
        CommonSettings(api_token=SecretStr("0123456789 abcdefgh"))


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("DREAMCTL_MAX_REQUEST_BYTES", "0"),
        ("DREAMCTL_MAX_REQUEST_BYTES", "-5"),
        ("DREAMCTL_LOG_LEVEL", "chatty"),
        ("DREAMCTL_DATA_ROOTS", "/"),
        ("REDIS_URL", "http://localhost:6379"),
        ("DREAMCTL_API_READ_TOKEN", "short-secret"),
        ("DREAMCTL_API_READ_TOKEN", "0123456789 abcdefgh"),
    ],
)
def test_unsafe_values_refused(monkeypatch: pytest.MonkeyPatch, name: str, value: str) -> None:
    monkeypatch.setenv(name, value)
    with pytest.raises(InvalidInput) as info:
        load_settings()
    assert info.value.field == name


def test_service_subclass_prefix(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("DREAMCTL_HOME", str(tmp_path / "h"))
    monkeypatch.setenv("DREAMCTL_PRIOR_STEPS", "7")
    monkeypatch.setenv("DREAMCTL_STEPS", "99")
    settings = load_settings(PriorSettings)
    assert isinstance(settings, PriorSettings)
    assert settings.steps == 7
    assert settings.home == (tmp_path / "h").resolve()
    monkeypatch.setenv("DREAMCTL_PRIOR_STEPS", "0")
    clear_settings_cache()
    with pytest.raises(InvalidInput) as info:
        load_settings(PriorSettings)
    assert info.value.field == "DREAMCTL_PRIOR_STEPS"


def test_load_settings_is_cached(monkeypatch: pytest.MonkeyPatch) -> None:
    first = load_settings()
    assert load_settings() is first
    assert load_settings(PriorSettings) is not first
    monkeypatch.setenv("DREAMCTL_LOG_LEVEL", "ERROR")
    assert load_settings().log_level == "INFO"
    clear_settings_cache()
    assert load_settings().log_level == "ERROR"


# --- path confinement --------------------------------------------------------------------------


@pytest.fixture
def roots(tmp_path: Path) -> tuple[CommonSettings, Path, Path, Path]:
    data, extra, outside = tmp_path / "data", tmp_path / "extra", tmp_path / "outside"
    for directory in (data / "amass", extra / "bvh", outside):
        directory.mkdir(parents=True)
    (data / "amass" / "walk.npz").write_bytes(b"x")
    (data / "amass" / "run.npz").write_bytes(b"x")
    (extra / "bvh" / "jump.bvh").write_bytes(b"x")
    (outside / "secret.npz").write_bytes(b"x")
    settings = CommonSettings(home=tmp_path / "home", data_roots=[data, extra])
    return settings, data.resolve(), extra.resolve(), outside.resolve()


def test_inside_allowed(roots: tuple[CommonSettings, Path, Path, Path]) -> None:
    settings, data, extra, _ = roots
    assert resolve_data_path(settings, str(data / "amass" / "walk.npz"), "path") == data / "amass/walk.npz"
    assert resolve_data_path(settings, "amass/walk.npz", "path") == data / "amass/walk.npz"
    assert resolve_data_path(settings, "bvh/jump.bvh", "path") == extra / "bvh/jump.bvh"
    assert resolve_data_path(settings, "amass/../amass/run.npz", "path") == data / "amass/run.npz"
    assert resolve_data_path(settings, "amass/*.npz", "path") == data / "amass" / "*.npz"
    found = resolve_data_paths(settings, "amass/*.npz", "path")
    assert found == [data / "amass/run.npz", data / "amass/walk.npz"]


@pytest.mark.parametrize(
    "user_path",
    ["../outside/secret.npz", "amass/../../outside/secret.npz", "../outside/*.npz", "amass/*/../../x"],
)
def test_dotdot_escape_refused(roots: tuple[CommonSettings, Path, Path, Path], user_path: str) -> None:
    with pytest.raises(InvalidInput) as info:
        resolve_data_path(roots[0], user_path, "body.files")
    assert info.value.field == "body.files"


def test_absolute_outside_refused(roots: tuple[CommonSettings, Path, Path, Path]) -> None:
    settings, data, _, outside = roots
    for path in (outside / "secret.npz", Path("/etc/passwd"), Path(f"{data}-sibling/x.npz")):
        with pytest.raises(InvalidInput, match="outside the data roots"):
            resolve_data_path(settings, str(path), "path")


def test_symlink_escape_refused(roots: tuple[CommonSettings, Path, Path, Path]) -> None:
    settings, data, _, outside = roots
    (data / "link").symlink_to(outside, target_is_directory=True)
    (data / "amass" / "sneaky.npz").symlink_to(outside / "secret.npz")
    with pytest.raises(InvalidInput):
        resolve_data_path(settings, "link/secret.npz", "path")
    with pytest.raises(InvalidInput):
        resolve_data_path(settings, "link/*.npz", "path")
    with pytest.raises(InvalidInput):
        resolve_data_path(settings, "amass/sneaky.npz", "path")
    with pytest.raises(InvalidInput, match=r"sneaky|secret"):
        resolve_data_paths(settings, "amass/*.npz", "path")


def test_malformed_refused(roots: tuple[CommonSettings, Path, Path, Path]) -> None:
    for bad in ("", "   ", "amass/\x00.npz"):
        with pytest.raises(InvalidInput):
            resolve_data_path(roots[0], bad, "path")
    with pytest.raises(InvalidInput, match="does not exist"):
        resolve_data_paths(roots[0], "amass/nope.npz", "path")


def test_read_token_from_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DREAMCTL_API_READ_TOKEN", TOKEN)
    settings = load_settings()
    assert settings.api_read_token is not None and settings.api_read_token.get_secret_value() == TOKEN
    assert TOKEN not in repr(settings)


def test_public_path_is_never_absolute(tmp_path: Path) -> None:
    settings = CommonSettings(home=tmp_path / "home", data_roots=[tmp_path / "data"])
    assert public_path(settings, tmp_path / "home" / "datasets" / "demo") == "datasets/demo"
    assert public_path(settings, tmp_path / "data" / "omomo" / "a.pt") == "omomo/a.pt"
    assert public_path(settings, "/opt/elsewhere/model") == "model"


def test_os_errors_are_bad_input(tmp_path: Path) -> None:
    """A name over the 255-byte limit made ``stat`` raise ENAMETOOLONG: a 500 found by schemathesis."""
    settings = CommonSettings(home=tmp_path, data_roots=[tmp_path])
    for user_path in ("0" * 300, f"{'x' * 300}/*.npz", f"a/{'y' * 300}"):
        with pytest.raises(InvalidInput) as info:
            resolve_data_paths(settings, user_path, "body.path")
        assert info.value.field == "body.path"
