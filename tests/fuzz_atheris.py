"""Coverage-guided fuzzing of one target with atheris (libFuzzer); see docs/fuzzing.md.

    pip install -e ".[fuzz]"
    python tests/fuzz_atheris.py TARGET [libFuzzer options] [CORPUS_DIR ...]
    python tests/fuzz_atheris.py TARGET -runs=1000000 -timeout=5 -rss_limit_mb=2048
    python tests/fuzz_atheris.py --write-seeds     # regenerate tests/fuzz_corpus/

TARGET is one of the names in ``fuzz_targets.TARGETS``. Without a corpus directory on the
command line the run reads the checked-in seeds ``tests/fuzz_corpus/TARGET/`` and writes the
inputs it finds interesting to a work directory ``$FLOWRIG_FUZZ_WORKDIR/TARGET`` (default
``/tmp/flowrig-fuzz/TARGET``, kept between runs), never into the checked-in seeds; a crashing
input is written there too (``-artifact_prefix``) and its path printed. Replay one input
with ``python tests/fuzz_atheris.py TARGET FILE``.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
CORPUS = HERE / "fuzz_corpus"
# The code under test: coverage feedback comes from these packages (tomllib: the TOML grammar
# in front of the config loader). Third-party C extensions (msgspec) are not instrumentable.
INSTRUMENT = ["rig", "drivers", "control", "sim", "tomllib", "fuzz_targets"]


def _import_targets(instrument: bool) -> object:
    sys.path.insert(0, str(HERE))
    sys.path.insert(1, str(HERE.parent))
    if not instrument:
        import fuzz_targets

        return fuzz_targets
    import atheris

    with atheris.instrument_imports(include=INSTRUMENT):
        import fuzz_targets
    return fuzz_targets


def write_seeds() -> None:
    import subprocess

    ft = _import_targets(instrument=False)
    try:  # the committed rig.toml, not a working copy someone is editing
        shipped = subprocess.run(
            ["git", "show", "HEAD:rig.toml"],
            cwd=HERE.parent,
            check=True,
            capture_output=True,
            text=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        shipped = (HERE.parent / "rig.toml").read_text(encoding="utf-8")
    for target, files in ft.seed_inputs(shipped).items():  # type: ignore[attr-defined]
        d = CORPUS / target
        d.mkdir(parents=True, exist_ok=True)
        for old in d.iterdir():
            old.unlink()
        for name, data in files.items():
            (d / name).write_bytes(data)
        print(f"{d.relative_to(HERE.parent)}: {len(files)} seeds")


def main(argv: list[str]) -> int:
    if len(argv) >= 2 and argv[1] == "--write-seeds":
        write_seeds()
        return 0
    ft = _import_targets(instrument=True)
    targets = ft.TARGETS  # type: ignore[attr-defined]
    if len(argv) < 2 or argv[1] not in targets:
        print(__doc__, file=sys.stderr)
        print(f"targets: {', '.join(targets)}", file=sys.stderr)
        return 2
    import atheris

    target = argv[1]
    options = [a for a in argv[2:] if a.startswith("-")]
    paths = [a for a in argv[2:] if not a.startswith("-")]
    if not paths:
        root = Path(
            os.environ.get("FLOWRIG_FUZZ_WORKDIR", Path(tempfile.gettempdir()) / "flowrig-fuzz")
        )
        work = root / target
        work.mkdir(parents=True, exist_ok=True)
        paths = [str(work), str(CORPUS / target)]
        if not any(o.startswith("-artifact_prefix=") for o in options):
            options.append(f"-artifact_prefix={work}/")
    atheris.Setup([argv[0], *options, *paths], targets[target])
    atheris.Fuzz()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
