"""The skip-without-torch entry points shared by the torch tests (test_vscale.py,
test_shift.py): without torch a pytest run skips and a script run exits 0 with
a message, like test_parity.py."""

from __future__ import annotations


def has_torch():
    try:
        import torch  # noqa: F401
    except ImportError:
        return False
    return True


def pytest_run(run):
    """``run()``, or pytest's skip without torch."""
    if not has_torch():
        import pytest
        pytest.skip("torch is not installed")
    run()


def script_main(name, run, what):
    """``run()`` and ``NAME: ok (WHAT)``, or a skip message without torch; 0."""
    if not has_torch():
        print(f"{name}: torch is not installed; skipped")
        return 0
    run()
    print(f"{name}: ok ({what})")
    return 0
