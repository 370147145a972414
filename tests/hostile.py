"""A hostile-store kit: every bad store of ``tests/test_untrusted.py`` is made from a
good one (built by ``gtcompile build`` from a fake SceneFlow tree) by one edit, the
way someone else's store could arrive: a manifest naming paths, links in or beside
the store, HDF5 links and external storage, metadata whose sizes lie.

The edits go through plain JSON / h5py / os calls, never through gtcompile's store
code (which is what is being tested).
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np

SUFFIX = {"zarr": ".zarr", "hdf5": ".h5"}


def copy_store(src: Path, dst: Path) -> Path:
    """A copy of the (closed, consolidated) store ``src`` at ``dst``."""
    src, dst = Path(src), Path(dst)
    if src.is_dir():
        shutil.copytree(src, dst, symlinks=True)
    else:
        shutil.copy2(src, dst)
    return dst


def is_zarr(store: Path) -> bool:
    return Path(store).is_dir()


def _sidecar(store: Path) -> Path:
    return store.with_name(store.name + ".parts")


def _h5_state(store: Path) -> dict:
    with h5py.File(store, "r") as f:
        return json.loads(np.asarray(f["manifest"][()]).tobytes())


def manifest(store: Path) -> dict:
    """The committed state as the store's files hold it."""
    store = Path(store)
    if is_zarr(store):
        return json.loads((store / "manifest.json").read_text())
    side = _sidecar(store) / "manifest.json"
    if side.is_file():
        return json.loads(side.read_text())
    return _h5_state(store)


def set_manifest(store: Path, state: dict) -> None:
    """Make ``state`` the store's committed state. HDF5: as a sidecar manifest extending
    the ``.h5`` (what a writer killed mid-build leaves), which readers take as the
    state, with its parts ``"loc": "side"`` where the edit says so."""
    store = Path(store)
    if is_zarr(store):
        (store / "manifest.json").write_text(json.dumps(state))
        return
    state = dict(state)
    state["base_generation"] = _h5_state(store)["generation"]
    _sidecar(store).mkdir(exist_ok=True)
    (_sidecar(store) / "manifest.json").write_text(json.dumps(state))


def edit_manifest(store: Path, fn) -> dict:
    """``fn(state)`` edits the state in place; it is written back (see
    :func:`set_manifest`)."""
    state = manifest(store)
    fn(state)
    set_manifest(store, state)
    return state


def part_names(store: Path) -> list[str]:
    return sorted(manifest(store)["parts"])


def first_part(store: Path) -> str:
    return part_names(store)[0]


def edit_part_json(store: Path, name: str, fn) -> None:
    """Zarr: ``fn(doc)`` edits ``parts/<name>/zarr.json`` (the array document, part
    metadata in ``attributes.gtcompile_part``) in place."""
    p = Path(store) / "parts" / name / "zarr.json"
    doc = json.loads(p.read_text())
    fn(doc)
    p.write_text(json.dumps(doc))


def h5_part_to_external_link(store: Path, name: str, target: Path) -> None:
    """HDF5: ``/parts/<name>`` becomes an ExternalLink to the same group in ``target``
    (a copy of the part in a file outside the store)."""
    with h5py.File(store, "r") as f, h5py.File(target, "w") as out:
        out.create_group("parts")
        f.copy(f[f"parts/{name}"], out["parts"], name=name)
    with h5py.File(store, "a") as f:
        del f[f"parts/{name}"]
        f[f"parts/{name}"] = h5py.ExternalLink(str(target), f"/parts/{name}")


def h5_part_data_to_external_storage(store: Path, name: str, victim: Path) -> None:
    """HDF5: ``/parts/<name>/data`` becomes a dataset whose bytes live in ``victim``
    (HDF5 external storage): the part's uncompressed bytes, written to ``victim``, in
    the layout of early writers (a plain byte dataset, no frame index), so that a
    reader following the external storage would read the part back from the file
    outside the store."""
    import zstandard

    with h5py.File(store, "a") as f:
        g = f[f"parts/{name}"]
        frames = np.asarray(g["data"][()]).tobytes()
        index = np.asarray(g["index"][()])
        length = int(g["data"].attrs["length"])
        dctx = zstandard.ZstdDecompressor()
        raw = b"".join(dctx.decompress(frames[int(o):int(o + n)]) for o, n in index)[:length]
        del g["data"], g["index"]
    Path(victim).write_bytes(raw)
    with h5py.File(store, "a") as f:
        f[f"parts/{name}"].create_dataset("data", shape=(len(raw),), dtype=np.uint8,
                                          external=[(str(victim), 0, len(raw))])


def plant_link(link: Path, target: Path) -> None:
    """Replace ``link`` (file or folder, if present) by a symbolic link to ``target``."""
    link = Path(link)
    if link.is_dir() and not link.is_symlink():
        shutil.rmtree(link)
    elif link.exists() or link.is_symlink():
        link.unlink()
    os.symlink(target, link)


def victim_dir(path: Path) -> Path:
    """A folder outside every store, with content to lose: ``a.txt``, ``sub/b.txt``."""
    path = Path(path)
    (path / "sub").mkdir(parents=True)
    (path / "a.txt").write_text("precious")
    (path / "sub" / "b.txt").write_text("precious too")
    return path


def victim_intact(path: Path) -> bool:
    path = Path(path)
    return ((path / "a.txt").read_text() == "precious"
            and (path / "sub" / "b.txt").read_text() == "precious too")


def key_in_part(store: Path, name: str) -> str:
    """A key the manifest maps to part ``name``."""
    return sorted(k for k, v in manifest(store)["samples"].items() if v[0] == name)[0]


# ------------------------------------------------------------------- the CLI
def run(*args):
    """``gtcompile ARGS`` in this process (click's runner)."""
    from click.testing import CliRunner
    from gtcompile_cli.main import main

    return CliRunner().invoke(main, [str(a) for a in args])


def assert_one_line_error(r, *words):
    """Exit code 1, a one-line ``Error: ...`` naming ``words``, no traceback."""
    assert r.exit_code == 1, r.output
    assert isinstance(r.exception, SystemExit), repr(r.exception)  # not a crash
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert lines and lines[-1].startswith("Error: "), r.output
    assert "Traceback" not in r.output
    for w in words:
        assert w in lines[-1], (w, lines[-1])
