"""``python -m pipeline.rekey``: the command over optimize.rekey (its tests: tests/optimize/test_rekey.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline import rekey


def test_rekey_cli_names_a_folder_that_is_no_cache(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    assert rekey.main([str(tmp_path)]) == 2
    assert "no members/<key>/meta.json" in caplog.text


def test_rekey_cli_reports_the_committed_cache_as_current(capsys: pytest.CaptureFixture,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(Path(__file__).resolve().parents[2])  # the cache's aug names its framing file from the root
    assert rekey.main(["models/reference/logits", "--dry-run"]) == 0  # nonzero if any file were refused
    out = capsys.readouterr().out
    assert " current; 0 faces" in out and "rekeyed" not in out and "would-rekey" not in out
