"""The ``sceneflow`` layout: FlyingThings3D, Driving and Monkaa (PFM)."""
from __future__ import annotations

import posixpath
from pathlib import Path

from gtcompile.datasets.layout import VIEWS, Layout, Sample, _found
from gtcompile.datasets.tree import join
from gtcompile.errors import DatasetLayoutError


_SCENEFLOW_PARTS = {"flyingthings3d": "FlyingThings3D", "driving": "Driving",
                    "monkaa": "Monkaa"}
_FT3D_SPLITS = {"TRAIN": "train", "TEST": "test"}


def _sceneflow_images(sample: Sample, pass_: str) -> tuple[Path, Path]:
    parts = sample.key.split("/")
    if sample.root is None or "disparity" not in parts:
        raise FileNotFoundError(f"cannot derive the images of {sample.key}: not a "
                                f"SceneFlow key (no disparity/ component) or no root")
    i = parts.index("disparity")
    name = posixpath.splitext(parts[-1])[0] + ".png"
    if isinstance(sample.root, str):  # a root at a URL
        base = join(sample.root, *parts[:i], f"frames_{pass_}pass", *parts[i + 1:-2])
        return join(base, "left", name), join(base, "right", name)
    base = sample.root.joinpath(*parts[:i], f"frames_{pass_}pass", *parts[i + 1:-2])
    return base / "left" / name, base / "right" / name


class SceneFlowLayout(Layout):
    """SceneFlow (FlyingThings3D, Driving, Monkaa), dense PFM ground truth.

    ROOT holds any of the three parts (folder names matched case-insensitively)::

        ROOT/
            FlyingThings3D/
                disparity/
                    TRAIN/                     split "train" (TRAIN/TEST: any case)
                        A/ B/ C/
                            0000/
                                left/  0006.pfm ... 0015.pfm
                                right/ 0006.pfm ... 0015.pfm
                    TEST/                      split "test"
                        A/ B/ C/ ...
                frames_cleanpass/              optional: images, same tree, .png
                    TRAIN/A/0000/left/0006.png, right/0006.png, ...
                frames_finalpass/              optional, same tree
            Driving/                           split "train" only
                disparity/35mm_focallength/scene_forwards/fast/left/0001.pfm
                frames_cleanpass/35mm_focallength/scene_forwards/fast/left/0001.png
            Monkaa/                            split "train" only
                disparity/<scene>/left/0048.pfm
                frames_cleanpass/<scene>/left/0048.png

    or ROOT is one part itself (ROOT named ``FlyingThings3D``, ``Driving`` or
    ``Monkaa``, containing ``disparity/``); its keys then start at ``disparity/``.

    Disparity files are ``disparity/**/{left,right}/*.pfm``. Every part present
    must contribute files for each view and split asked for, and every
    FlyingThings3D file must lie under ``TRAIN/`` or ``TEST/``. The other view is
    the same name under the sibling ``right/`` (``left/``) folder; the images are
    the same relative path below ``frames_cleanpass/`` (else ``frames_finalpass/``)
    with ``.png``.

    Honours ``split`` (``"train"``, ``"test"``, ``"all"``) and ``views``.
    :func:`load_disparity` returns absolute values.
    """

    name = "sceneflow"
    summary = "FlyingThings3D/, Driving/, Monkaa/ with disparity/**/{left,right}/*.pfm"
    views = ("left", "right")
    splits = ("train", "test")
    absolute_values = True
    expected = "FlyingThings3D/, Driving/ or Monkaa/ with disparity/**/{views}/*.pfm"
    images = "frames_cleanpass/ or frames_finalpass/ mirroring disparity/ with .png"
    passes = ("clean", "final")
    detected_by = ("``FlyingThings3D/``, ``Driving/`` or ``Monkaa/`` (any case), or ROOT\n"
                   "is one of them and holds ``disparity/``")

    def pair_images(self, sample, pass_):
        return _sceneflow_images(sample, pass_)

    def detects(self, tree, root, names, base):
        return any(n.lower() in _SCENEFLOW_PARTS and tree.isdir(tree.join(root, n))
                   for n in names) or (base.lower() in _SCENEFLOW_PARTS
                                       and tree.isdir(tree.join(root, "disparity")))

    def _parts(self, tree, root: str, views_glob: str) -> list[tuple[tuple[str, ...], str]]:
        dirs, _ = tree.listing(root)
        parts: dict[str, str] = {}
        for d in dirs:
            canon = _SCENEFLOW_PARTS.get(d.lower())
            if canon is None:
                continue
            if canon in parts:
                raise DatasetLayoutError(
                    f"{root} holds both {parts[canon]}/ and {d}/; keep one {canon} folder")
            parts[canon] = d
        if parts:
            return [((d,), canon) for canon, d in sorted(parts.items())]
        expected = self.expected.format(views=views_glob)
        if "disparity" in dirs:
            names = [tree.basename(root), tree.realname(root)]
            for n in names:
                canon = _SCENEFLOW_PARTS.get(n.lower())
                if canon is not None:
                    return [((), canon)]
            raise DatasetLayoutError(
                f"expected {expected} under {root}; found disparity/ directly in it, but "
                f"a single SceneFlow part is recognised by the folder name, and "
                f"{tree.basename(root)!r} is none of FlyingThings3D, Driving, Monkaa "
                f"(pass the folder above it, or name it after its part)")
        raise DatasetLayoutError(f"expected {expected} under {root}; {_found(tree, root)}")

    def find(self, root, opts):
        tree = opts.tree
        root_path = tree.path(root)
        views_glob = opts.views[0] if len(opts.views) == 1 else "{left,right}"
        out: list[Sample] = []
        for prefix, canon in self._parts(tree, root, views_glob):
            base = tree.join(root, *prefix)
            pre = "/".join(prefix + ("disparity",)) + "/"
            where = pre.rstrip("/")
            disp = tree.join(base, "disparity")
            if not tree.isdir(disp):
                raise DatasetLayoutError(
                    f"expected {where}/ (SceneFlow ground truth) under {root}; "
                    f"in {'/'.join(prefix) or '.'}/ {_found(tree, base)}")
            leaves: dict[tuple[str, ...], set[str]] = {}
            for rel, files in tree.walk(disp):
                if rel and rel[-1] in VIEWS:
                    names = {f for f in files if f.endswith(".pfm")}
                    if names:
                        leaves[rel] = names
            if tree.isdir(tree.join(base, "frames_cleanpass")):
                img_root = tree.join(base, "frames_cleanpass")
            elif tree.isdir(tree.join(base, "frames_finalpass")):
                img_root = tree.join(base, "frames_finalpass")
            else:
                img_root = None
            img_cache: dict[tuple[str, ...], set[str]] = {}
            pairs: dict[tuple[tuple[str, ...], str], tuple[Path, Path]] = {}
            seq_paths: dict[tuple[str, ...], tuple[Path, Path | None]] = {}

            def images(rel_dir):
                got = img_cache.get(rel_dir)
                if got is None:
                    got = set(tree.listing(tree.join(img_root, *rel_dir))[1])
                    img_cache[rel_dir] = got
                return got

            disp_path = tree.path(disp)

            counts = {v: 0 for v in opts.views}
            for rel in sorted(leaves):
                view = rel[-1]
                if canon == "FlyingThings3D":
                    split = _FT3D_SPLITS.get(rel[0].upper()) if len(rel) > 1 else None
                    if split is None:
                        raise DatasetLayoutError(
                            f"{pre}{'/'.join(rel)}/ under {root}: FlyingThings3D "
                            f"disparities must lie under {pre}TRAIN/ or {pre}TEST/, "
                            f"found {rel[0]!r} instead")
                else:
                    split = "train"
                if view not in opts.views or (opts.split != "all" and split != opts.split):
                    continue
                other_rel = rel[:-1] + ("right" if view == "left" else "left",)
                other_names = leaves.get(other_rel, ())
                reldir = "/".join(rel)
                other_dir = "/".join(other_rel)
                seq = seq_paths.get(rel[:-1])
                if seq is None:  # left/ and right/ share their parent's parsed Path
                    seq = (tree.path(disp_path, *rel[:-1]),
                           None if img_root is None else tree.path(img_root, *rel[:-1]))
                    seq_paths[rel[:-1]] = seq
                leaf = tree.child(seq[0], view)
                if img_root is not None:
                    img_l = images(rel[:-1] + ("left",))
                    img_r = images(rel[:-1] + ("right",))
                    img_l_dir = tree.child(seq[1], "left")
                    img_r_dir = tree.child(seq[1], "right")
                for name in leaves[rel]:
                    other = f"{pre}{other_dir}/{name}" if name in other_names else None
                    left = right = None
                    if img_root is not None:
                        png = name[:-4] + ".png"
                        if png in img_l and png in img_r:
                            # both views' samples share one pair of Path objects
                            pair = pairs.get((rel[:-1], png))
                            if pair is None:
                                pair = (tree.child(img_l_dir, png), tree.child(img_r_dir, png))
                                pairs[(rel[:-1], png)] = pair
                            left, right = pair
                    out.append(Sample(f"{pre}{reldir}/{name}", tree.child(leaf, name),
                                      self.name, view, canon, split, other, left, right,
                                      False, root_path))
                    counts[view] += 1
            if opts.split == "test" and canon != "FlyingThings3D":
                continue  # Driving and Monkaa have no test split
            for view, n in counts.items():
                if n == 0:
                    sub = {"all": "", "train": "TRAIN/", "test": "TEST/"}[opts.split] \
                        if canon == "FlyingThings3D" else ""
                    raise DatasetLayoutError(
                        f"no SceneFlow disparity files for split={opts.split!r}, "
                        f"view {view!r}: {pre}{sub}**/{view}/*.pfm matched nothing "
                        f"under {root}")
        if not out:
            raise DatasetLayoutError(
                f"no SceneFlow disparity files for split={opts.split!r} under {root}: "
                f"FlyingThings3D/disparity/TEST/**/{views_glob}/*.pfm matched nothing "
                f"(Driving and Monkaa have no test split)")
        return out
