"""Caches and run outputs go to the user cache directory, never into the source tree (issue 29): $CHANGEDET_HOME,
else $XDG_CACHE_HOME/changedet, else ~/.cache/changedet (changedet.paths.project_data_dir), for the default run
report folder, the Prefect home and the demo."""

from __future__ import annotations

from pathlib import Path

import pytest

from changedet.paths import ROOT, project_data_dir, user_cache_dir


@pytest.fixture()
def clean_env(monkeypatch, tmp_path):
    for var in ("CHANGEDET_HOME", "XDG_CACHE_HOME", "PREFECT_HOME"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    return tmp_path


def test_default_is_the_user_cache_directory(clean_env):
    d = project_data_dir()
    assert d == clean_env / "home" / ".cache" / "changedet" and d.is_dir()
    assert not d.is_relative_to(ROOT)


def test_xdg_cache_home_is_honoured_and_a_relative_one_ignored(monkeypatch, clean_env):
    monkeypatch.setenv("XDG_CACHE_HOME", str(clean_env / "xdg"))
    assert project_data_dir() == clean_env / "xdg" / "changedet"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/cache")
    assert user_cache_dir() == clean_env / "home" / ".cache" / "changedet"


def test_changedet_home_wins(monkeypatch, clean_env):
    monkeypatch.setenv("XDG_CACHE_HOME", str(clean_env / "xdg"))
    monkeypatch.setenv("CHANGEDET_HOME", str(clean_env / "mine"))
    assert project_data_dir() == clean_env / "mine"


def test_run_outputs_and_prefect_home_leave_the_source_tree_alone(monkeypatch, clean_env):
    monkeypatch.setenv("XDG_CACHE_HOME", str(clean_env / "xdg"))
    from flows.env import prefect_home
    from flows.nightly import default_out

    for p in (default_out(), prefect_home()):
        assert Path(p).is_relative_to(clean_env / "xdg" / "changedet"), p
        assert not Path(p).is_relative_to(ROOT), p
