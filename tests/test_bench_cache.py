"""The tracking bench's on-disk caches (identification per plant, preload selection) are keyed
on what produced them: a new fit or a changed law never reuses an old result."""

from __future__ import annotations

import json
from dataclasses import replace

from vertip.server.commands import bench_tracking as bt
from vertip.server.dynamics import shipped_sim_file


def _fit():
    from vertip.core.identification import DynamicsCalibration

    return DynamicsCalibration.from_dict(json.loads(shipped_sim_file("paper").read_text())["dynamics"])


def _fake_package(tmp_path, monkeypatch, rel: str, text: str):
    """A package tree the bench's code keys read (bench_tracking's __file__ pointed into it), the
    cache in tmp_path, and one source file ``rel`` holding ``text``; returns that file."""
    pkg = tmp_path / "pkg"
    for d in ("core/control", "server/control", "server/commands"):
        (pkg / d).mkdir(parents=True)
    src = pkg / rel
    src.write_text(text)
    monkeypatch.setattr(bt, "__file__", str(pkg / "server" / "commands" / "bench_tracking.py"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    return src


def test_preload_cache_follows_the_fit_not_the_chosen_preload(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    cal = _fit()
    p = bt._preload_path("paper", cal)
    assert p.parent == tmp_path / "vertip" and p.name.startswith("preload-paper-")
    assert bt._preload_path("paper", replace(cal, cable_preload_mm=0.3)) == p  # what was chosen: same entry
    assert bt._preload_path("paper", replace(cal, lag_s=cal.lag_s + 0.01)) != p  # a new fit: a new selection
    assert bt._preload_path("random:1", cal) != p


def test_code_key_changes_with_the_source_it_covers(tmp_path, monkeypatch):
    pkg = tmp_path / "pkg"
    (pkg / "core" / "control").mkdir(parents=True)
    (pkg / "server" / "commands").mkdir(parents=True)
    law = pkg / "core" / "control" / "law.py"
    law.write_text("K = 0.35\n")
    monkeypatch.setattr(bt, "__file__", str(pkg / "server" / "commands" / "bench_tracking.py"))
    k1 = bt._code_key("core/control")
    assert bt._code_key("core/control") == k1
    law.write_text("K = 0.2\n")
    assert bt._code_key("core/control") != k1
    assert bt._code_key("core/control", extra="fit") != bt._code_key("core/control")


def test_preload_cache_follows_the_estimator(tmp_path, monkeypatch):
    """The selection runs the whole closed loop: a changed estimator (its tangent feeds the law and
    the selection's score) re-selects (a stale 0.1 mm entry cost cosserat star@11.25 0.3 mm)."""
    est = _fake_package(tmp_path, monkeypatch, "core/estimation.py", "A = 1\n")
    p = bt._preload_path("paper", _fit())
    est.write_text("A = 2\n")
    assert bt._preload_path("paper", _fit()) != p


def test_both_caches_follow_the_reference_correction(tmp_path, monkeypatch):
    """Identification and preload selection measure through the reference-marker correction: a changed
    correction re-identifies and re-selects (a fit that absorbed the camera's bias cost harsh 1.5 mm)."""
    ref = _fake_package(tmp_path, monkeypatch, "core/reference.py", "TAU = 2.0\n")
    p, k = bt._preload_path("paper", _fit()), bt._code_key(*bt._IDENT_CODE)
    ref.write_text("TAU = 1.0\n")
    assert bt._preload_path("paper", _fit()) != p
    assert bt._code_key(*bt._IDENT_CODE) != k
