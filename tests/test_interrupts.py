"""A Ctrl-C that lands in a weakref callback or a ``__del__`` (where Python prints the
KeyboardInterrupt and drops it) still stops ``build`` and ``export`` with exit 130,
what was built kept (``gtcompile_cli.interrupts``)."""
from __future__ import annotations

import json
import os
import signal
import weakref

import pytest
from click.testing import CliRunner

from gtcompile.store import open_store
from gtcompile_cli.interrupts import interrupt_guard
from gtcompile_cli.main import main

from fake_trees import make_sceneflow


class _Obj:
    pass


def _sigint_inside_a_weakref_callback() -> None:
    """Deliver SIGINT while the main thread runs a weakref callback: Python raises
    the KeyboardInterrupt there, then drops it as unraisable."""
    def callback(_ref):
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(10_000):  # bytecodes for the handler to run between
            pass
    o = _Obj()
    ref = weakref.ref(o, callback)
    del o
    assert ref() is None


@pytest.fixture
def default_sigint():
    if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        pytest.skip("SIGINT does not have Python's default handler here")


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_python_drops_such_an_interrupt(default_sigint):
    """What the guard is for (if this ever fails, Python stopped dropping it)."""
    _sigint_inside_a_weakref_callback()  # no KeyboardInterrupt comes out


def test_the_guard_raises_it_again_at_the_next_check(default_sigint):
    with interrupt_guard() as guard:
        guard.check()  # nothing pending
        _sigint_inside_a_weakref_callback()
        assert guard.pending
        with pytest.raises(KeyboardInterrupt):
            guard.wrap(None)("an event")
        with pytest.raises(KeyboardInterrupt):  # an ordinary one still raises at once
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(10_000):
                pass
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored


def _interrupt_on_call(n: int, fn):
    calls = [0]

    def wrapper(*args, **kwargs):
        calls[0] += 1
        if calls[0] == n:
            _sigint_inside_a_weakref_callback()
        return fn(*args, **kwargs)
    return wrapper


def _run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_export_stops_at_a_dropped_ctrl_c(default_sigint, tmp_path, monkeypatch):
    import gtcompile.export as ex

    tree = make_sceneflow(tmp_path / "sf", n=2, size=(24, 48), with_images=False)
    store = tmp_path / "s.zarr"
    assert _run("build", tree.root, "-o", store, "--workers", 1, "-q").exit_code == 0
    monkeypatch.setattr(ex, "dense_arrays", _interrupt_on_call(3, ex.dense_arrays))
    r = _run("export", store, tmp_path / "out", "--sources", tree.root, "--json")
    assert r.exit_code == 130, r.output
    d = json.loads(r.stdout)
    assert d["kind"] == "interrupted" and d["saved"] == 3 and d["total"] == 8
    assert "Exception ignored" not in r.output  # the dropped one is not printed


def test_build_stops_at_a_dropped_ctrl_c(default_sigint, tmp_path, monkeypatch):
    from gtcompile.pipeline.summary import BuildSummary

    tree = make_sceneflow(tmp_path / "sf", n=2, size=(24, 48), with_images=False)
    store = tmp_path / "s.zarr"
    # the committer counts each result in the main thread, right before its progress event
    monkeypatch.setattr(BuildSummary, "add_built",
                        _interrupt_on_call(3, BuildSummary.add_built))
    r = _run("build", tree.root, "-o", store, "--workers", 1, "--commit-interval", 0,
             "--json")
    assert r.exit_code == 130, r.output
    assert json.loads(r.stdout)["kind"] == "interrupted"
    with open_store(store) as s:
        assert 3 <= len(s) < 8  # what was built before the Ctrl-C is committed
