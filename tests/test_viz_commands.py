"""`cdec-sumo view` (cdec_sumo.viz.commands): opens the viewer where it can, says how otherwise."""

from __future__ import annotations

import pytest

from cdec_sumo.cli import main
from cdec_sumo.viz import commands


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("view")
    assert main(["simulate", "--episodes", "1", "--out", str(out / "run"), "--rerun", str(out / "r.rrd")]) == 0
    return out / "r.rrd"


def no_display(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(commands.sys, "platform", "linux")


def test_view_without_display_prints_how_to_open_bound_to_localhost(recording, monkeypatch, capsys):
    no_display(monkeypatch)
    monkeypatch.setattr(commands.subprocess, "call", lambda *a, **k: pytest.fail("must not start a viewer"))
    assert main(["view", str(recording)]) == 0
    text = capsys.readouterr().out
    assert f"rerun {recording}" in text
    assert "--serve-web --bind 127.0.0.1" in text


def test_view_with_display_starts_the_native_viewer_on_the_file(recording, monkeypatch):
    monkeypatch.setenv("DISPLAY", ":0")
    calls = []
    monkeypatch.setattr(commands.subprocess, "call", lambda cmd, **k: calls.append(cmd) or 0)
    assert main(["view", str(recording)]) == 0
    assert calls and calls[0][1:3] == ["-m", "rerun"] and calls[0][-1] == str(recording)


def test_view_web_serves_on_localhost_only(recording, monkeypatch):
    no_display(monkeypatch)
    calls = []
    monkeypatch.setattr(commands.subprocess, "call", lambda cmd, **k: calls.append(cmd) or 0)
    assert main(["view", "--web", str(recording)]) == 0
    cmd = calls[0]
    assert "--serve-web" in cmd and cmd[cmd.index("--bind") + 1] == "127.0.0.1"


@pytest.mark.parametrize("content", [None, b"", b"not a recording at all"])
def test_view_of_a_missing_or_broken_file_is_one_line_exit_2(tmp_path, capsys, content):
    path = tmp_path / "x.rrd"
    if content is not None:
        path.write_bytes(content)
    assert main(["view", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(path) in err
