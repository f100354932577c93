"""Helpers of the bad-input corpus (tests/test_bad_input*.py): a command's ``main(argv)`` run in
process must print one line ``error: ...`` naming the argument or file, exit with status 2 (by
return or by argparse's SystemExit), print no traceback and write nothing."""
from __future__ import annotations

from pathlib import Path


def files_under(folder: Path) -> dict[str, bytes]:
    """Relative path -> bytes of every file under ``folder`` ({} when it does not exist)."""
    folder = Path(folder)
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()} \
        if folder.exists() else {}


def expect_refusal(capfd, main, argv: list, *needles: str, unchanged: Path | None = None) -> str:
    """``main(argv)`` ends with status 2 and exactly one stderr line holding ``error:`` and every
    needle, and no traceback; the files under ``unchanged`` are byte for byte as before."""
    before = files_under(unchanged) if unchanged is not None else None
    capfd.readouterr()
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:  # argparse-style refusals
        rc = e.code
    captured = capfd.readouterr()
    # pybullet's import banner ("pybullet build time: ...") is printed by its C code, not a message of ours
    err = [line for line in captured.err.strip().splitlines() if not line.startswith("pybullet build time")]
    assert rc == 2, (rc, captured.err[-2000:])
    assert "Traceback" not in captured.err and "Traceback" not in captured.out, captured.err[-2000:]
    assert len(err) == 1 and "error: " in err[0], err
    for needle in needles:
        assert needle in err[0], (needle, err[0])
    if unchanged is not None:
        assert files_under(unchanged) == before
    return err[0]
