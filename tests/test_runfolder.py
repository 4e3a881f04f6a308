"""Run folders: a start that ended before its print ran leaves none behind."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from fcpd.config import FcpdConfig, StoreConfig
from fcpd.recording import PrintRecorder
from fcpd.runfolder import RunFolder


def test_a_folder_holding_only_its_config_is_removed_and_one_with_windows_stays(
        tmp_path: Path) -> None:
    unused = RunFolder(tmp_path, "run-0.3N")
    unused.write_config(FcpdConfig())
    assert unused.remove_if_unused() and not unused.path.exists()
    used = RunFolder(tmp_path, "run-0.3N")
    used.write_config(FcpdConfig())
    used.windows_path.write_text("{}\n")
    assert not used.remove_if_unused()
    assert sorted(p.name for p in used.path.iterdir()) == ["config.toml", "windows.jsonl"]


def test_an_abandoned_recorder_closes_its_store_and_removes_its_folder(tmp_path: Path) -> None:
    cfg = FcpdConfig(store=StoreConfig(path=str(tmp_path / "t.sqlite")))

    async def main() -> Path:
        rec = await PrintRecorder.open(cfg, tmp_path / "runs", "run-0.3N", transfer=True)
        assert (rec.folder.path / "config.toml").exists()
        await rec.abandon()
        return rec.folder.path

    path = asyncio.run(main())
    assert not path.exists() and list((tmp_path / "runs").iterdir()) == []
    assert (tmp_path / "t.sqlite").exists()  # the store itself is kept


def test_a_config_that_cannot_be_written_leaves_no_folder(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def full_disk(self: RunFolder, cfg: FcpdConfig) -> None:
        (self.path / "config.toml").write_text("[control]\n")  # cut short
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(RunFolder, "write_config", full_disk)
    cfg = FcpdConfig(store=StoreConfig(enabled=False))
    with pytest.raises(OSError, match="No space left"):
        asyncio.run(PrintRecorder.open(cfg, tmp_path / "runs", "run-0.3N", transfer=False))
    assert list((tmp_path / "runs").iterdir()) == []
