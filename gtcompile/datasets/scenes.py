"""What the scene-folder layouts (``middlebury``, ``eth3d``) share: one folder per
scene directly below ROOT."""
from __future__ import annotations

from gtcompile.datasets.layout import Layout, _found
from gtcompile.errors import DatasetLayoutError


class _SceneFolderLayout(Layout):
    """Scene folders directly below ROOT, one pair each."""

    gt_names: tuple[tuple[str, str | None], ...] = ()

    def _image_dir(self, tree, root: str, scenes_dir: str, pre: str, scene: str) -> str:
        return tree.join(scenes_dir, scene)

    def _scan_root(self, tree, root: str) -> tuple[str, str]:
        """(directory holding the scene folders, key prefix)."""
        return root, ""

    def _hint(self, tree, root: str, dirs: list[str]) -> str:
        return ""

    def find(self, root, opts):
        tree = opts.tree
        root_path = tree.path(root)
        scenes_dir, pre = self._scan_root(tree, root)
        dirs, _ = tree.listing(scenes_dir)
        left_names = " or ".join(g[0] for g in self.gt_names)
        out = []
        no_gt = []
        n_scenes = 0
        found_views = {v: 0 for v in opts.views}
        for scene in dirs:
            _, files = tree.listing(tree.join(scenes_dir, scene))
            have = [g for g in self.gt_names if g[0] in files]
            if len(have) > 1:
                raise DatasetLayoutError(
                    f"{tree.join(scenes_dir, scene)} holds both "
                    f"{' and '.join(g[0] for g in have)}; keep one ground truth per scene")
            if not have:
                if "im0.png" in files:
                    no_gt.append(scene)
                continue
            n_scenes += 1
            gl, gr = have[0]
            exists = {"left": gl, "right": gr if gr in files else None}
            img_dir = self._image_dir(tree, root, scenes_dir, pre, scene)
            _, img_files = tree.listing(img_dir)
            left = right = None
            if "im0.png" in img_files and "im1.png" in img_files:
                left, right = tree.path(img_dir, "im0.png"), tree.path(img_dir, "im1.png")
            for view in opts.views:
                fname = exists[view]
                if fname is None:
                    continue
                oname = exists["right" if view == "left" else "left"]
                other = f"{pre}{scene}/{oname}" if oname else None
                out.append(self._sample(tree, root, root_path, f"{pre}{scene}/{fname}", view,
                                        scene, None, other, left, right))
                found_views[view] += 1
        if n_scenes == 0:
            images_only = (f"; {len(no_gt)} of them have im0.png but no {left_names}"
                           if no_gt else "")
            raise DatasetLayoutError(
                f"expected {self.expected} under {scenes_dir}; "
                f"{_found(tree, scenes_dir)}{images_only}{self._hint(tree, root, dirs)}")
        if no_gt:
            shown = ", ".join(s + "/" for s in no_gt[:8]) + (", ..." if len(no_gt) > 8 else "")
            raise DatasetLayoutError(
                f"{len(no_gt)} scene folder(s) under {scenes_dir} have im0.png but no "
                f"{left_names} ground truth: {shown} (test scenes? point ROOT at a "
                f"folder of training scenes only)")
        for view, n in found_views.items():
            if n == 0:
                names = " or ".join(f"*/{g[1]}" for g in self.gt_names if g[1])
                raise DatasetLayoutError(
                    f"no {view}-view ground truth under {scenes_dir}: {names} "
                    f"matched nothing")
        return out
