"""rig.logio.read_metadata: the footer -> summary offsets -> metadata index path against mcap's
reader, and the logs it leaves to mcap (no summary offsets, cut short, not MCAP)."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from rig.config import RigConfig
from rig.dryrun import run_lockstep
from rig.logio import _metadata_by_index, read_metadata


def _by_mcap(path: Path) -> dict[str, dict[str, str]]:
    with path.open("rb") as fh:
        return {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("meta") / "run.mcap"
    asyncio.run(run_lockstep(RigConfig(), 0.2, p))
    return p


def test_a_flowrig_log_by_its_index(log: Path) -> None:
    fast = _metadata_by_index(log)
    assert fast is not None and fast == _by_mcap(log) == read_metadata(log)
    assert {"flowrig", "config", "versions", "plant"} <= set(fast)


def _written(path: Path, **options: bool) -> None:
    with path.open("wb") as fh:
        w = Writer(fh, **options)  # type: ignore[arg-type]
        w.start()
        w.add_metadata("first", {"a": "1", "ü": "ß"})
        w.add_metadata("second", {})
        w.finish()


def test_other_writers_options(tmp_path: Path) -> None:
    with_offsets, without = tmp_path / "with.mcap", tmp_path / "without.mcap"
    _written(with_offsets)
    _written(without, use_summary_offsets=False)
    want = {"first": {"a": "1", "ü": "ß"}, "second": {}}
    assert _metadata_by_index(with_offsets) == want
    assert _metadata_by_index(without) is None  # no offsets: left to mcap
    assert read_metadata(with_offsets) == read_metadata(without) == want


def test_cut_or_foreign_files_are_left_to_mcap(log: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log.read_bytes()[:-100])
    assert _metadata_by_index(cut) is None
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all" * 10)
    assert _metadata_by_index(junk) is None
    with pytest.raises(Exception):  # noqa: B017  # mcap's own error for a broken file
        read_metadata(junk)


def test_git_revision_is_the_checkout_s() -> None:
    import shutil
    import subprocess

    from rig.dryrun import _git_revision

    root = Path(__file__).resolve().parent.parent
    if shutil.which("git") is None or not (root / ".git").exists():
        pytest.skip("not a git checkout")
    rev = subprocess.run(
        ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()
    dirty = subprocess.run(
        ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    assert _git_revision() == rev + ("+dirty" if dirty else "")


async def test_a_rerun_s_new_log_names_the_checkout_s_revision(tmp_path: Path) -> None:
    """The compiled re-run starts its git call first and reads it when it opens the new log
    (rig.dryrun.git_revision_started): the log gets the revision every log gets."""
    pytest.importorskip("numba")
    from rig.dryrun import _git_revision, git_revision_started
    from rig.replay import rerun

    log, new = tmp_path / "a.mcap", tmp_path / "b.mcap"
    await run_lockstep(RigConfig(), 0.2, log)
    got = await rerun(log, new)
    assert got.engine == "compiled"
    want = _git_revision()
    assert read_metadata(new)["flowrig"]["git_revision"] == want
    later = git_revision_started()
    assert later() == later() == want  # read once, the same answer after
