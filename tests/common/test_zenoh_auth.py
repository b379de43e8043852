"""Zenoh credentials under DREAMCTL_HOME: created once, private, shared by every process."""

from __future__ import annotations

import json
import multiprocessing
from pathlib import Path

import pytest

from protos.errors import InvalidInput
from services.common.zenoh_auth import IDENTITIES, dictionary_users, ensure_credentials


def test_first_start_creates_private_files_and_later_starts_reuse_them(tmp_path: Path) -> None:
    root = tmp_path / "zenoh"
    first = ensure_credentials(root)
    assert oct(root.stat().st_mode & 0o777) == "0o700"
    for path in [first.dictionary, *(root / f"{i}.json" for i in IDENTITIES)]:
        assert oct(path.stat().st_mode & 0o777) == "0o600", path
    assert dictionary_users(first.dictionary) == list(IDENTITIES)
    assert len({first.password(i) for i in IDENTITIES}) == 3 and all(
        len(p) >= 40 for p in first.passwords.values()
    )
    assert ensure_credentials(root).passwords == first.passwords
    assert json.loads((root / "robot.json").read_text()) == {
        "user": "robot",
        "password": first.password("robot"),
    }


def test_a_lost_identity_is_regenerated_and_the_dictionary_follows(tmp_path: Path) -> None:
    first = ensure_credentials(tmp_path)
    (tmp_path / "operator.json").unlink()
    second = ensure_credentials(tmp_path)
    assert second.password("gateway") == first.password("gateway")
    assert second.password("operator") != first.password("operator")
    assert f"operator:{second.password('operator')}\n" in second.dictionary.read_text()


def _load(root: str) -> dict[str, str]:
    return ensure_credentials(Path(root)).passwords


def test_processes_starting_together_agree_on_one_set(tmp_path: Path) -> None:
    with multiprocessing.get_context("spawn").Pool(3) as pool:
        results = pool.map(_load, [str(tmp_path / "z")] * 3)
    assert results[0] == results[1] == results[2]


def test_group_readable_credentials_are_refused(tmp_path: Path) -> None:
    ensure_credentials(tmp_path)
    (tmp_path / "gateway.json").chmod(0o644)
    with pytest.raises(InvalidInput, match="group or others") as err:
        ensure_credentials(tmp_path)
    assert err.value.field == "zenoh_credentials"


def test_a_malformed_dictionary_line_names_the_line(tmp_path: Path) -> None:
    path = tmp_path / "users.txt"
    path.write_text("gateway:x\n\nno-colon\n")
    with pytest.raises(InvalidInput, match=r"users.txt:3"):
        dictionary_users(path)
