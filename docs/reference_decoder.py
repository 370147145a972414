"""Reference decoder of the gtcompile mode store, written from docs/format.md alone.

It never imports gtcompile: it shows that the format can be re-implemented from
the specification (section numbers below are those of ``docs/format.md``), and the
test suite checks it against gtcompile's fast kernels on every test store. It is
slow on purpose (plain numpy and Python loops over rows; clarity over speed).

Containers need what their format needs: ``zarr`` (a Zarr v3 store, §6), ``h5py``
and ``zstandard`` (an HDF5 store, §7). The segment itself (§5) is decoded with
numpy alone.

Usage::

    python docs/reference_decoder.py STORE            # list keys and shapes
    python docs/reference_decoder.py STORE KEY        # decode one sample, print a summary

    import reference_decoder as ref                   # (docs/ on sys.path)
    with ref.open_store("sceneflow.zarr") as s:
        t = s.read(key)                               # dict of numpy arrays
        t["valid"], t["index"], t["offsets"], t["mu"], t["count"]
"""
from __future__ import annotations

import base64
import hashlib
import json
import math
import os
import sys

import numpy as np

__all__ = ["open_store", "RefStore", "decode_segment", "segment_checksum",
           "decode_bands_column", "MODE1_NAN"]

#: What a table read without its ground truth holds as every mode-1 mean (§5).
MODE1_NAN = np.uint32(0x7FC00000)
_READS = ("3", "4")  # major versions this decoder reads (§1); they differ only in hashes


class FormatError(ValueError):
    """The store breaks docs/format.md."""


# ----------------------------------------------------------------- §4 columns
def decode_bands_column(entry) -> tuple[int, np.ndarray, np.ndarray]:
    """``[bh, band_off, band_rest]`` of the part column ``bands`` (§4): each array
    base64 of little-endian uint64."""
    bh, off, rest = entry
    band_off = np.frombuffer(base64.b64decode(off), dtype="<u8").astype(np.int64)
    band_rest = np.frombuffer(base64.b64decode(rest), dtype="<u8").astype(np.int64)
    return int(bh), band_off, band_rest


# ----------------------------------------------------------------- §5 checksum
def segment_checksum(seg: bytes, bh: int, band_off: np.ndarray, band_rest: np.ndarray,
                     kind: str = "xxh3-128") -> str:
    """The checksum column's value (§5) over ``bh``, ``band_off`` and ``band_rest`` as
    little-endian int64, then the segment's bytes: ``"xxh3-128:"`` + hex XXH3-128 with
    the tag ``b"gtcompile-segment-v4"`` (format 4), or with ``kind="blake2b-128"`` the
    bare hex BLAKE2b-128 with the tag ``b"gtcompile-segment-v3"`` (format 3)."""
    if kind == "blake2b-128":
        h = hashlib.blake2b(digest_size=16)
        h.update(b"gtcompile-segment-v3")
    else:
        import xxhash

        h = xxhash.xxh3_128()
        h.update(b"gtcompile-segment-v4")
    h.update(np.array([bh], "<i8").tobytes())
    h.update(np.asarray(band_off, "<i8").tobytes())
    h.update(np.asarray(band_rest, "<i8").tobytes())
    h.update(bytes(seg))
    return h.hexdigest() if kind == "blake2b-128" else "xxh3-128:" + h.hexdigest()


def checksum_kind(value: str) -> str:
    """Which algorithm a checksum column value names (§5): a bare 32-digit hex value
    is format 3's BLAKE2b-128."""
    return value.split(":", 1)[0] if ":" in value else "blake2b-128"


# ----------------------------------------------------------------- §5 segment
def _size(width: int, n: int) -> int:
    """Bytes of a field of ``n`` values of ``width`` bytes (0: 4-bit values)."""
    return (n + 1) // 2 if width == 0 else width * n


def _field(buf: np.ndarray, pos: int, n: int, width: int) -> tuple[np.ndarray, int]:
    """``n`` unsigned values of ``width`` bytes stored as byte planes (plane ``j`` =
    byte ``j``, little endian, of every value), or as nibbles for width 0 (value
    ``2i`` in the low nibble of byte ``i``). Returns (values as int64, next pos)."""
    size = _size(width, n)
    if pos + size > buf.shape[0]:
        raise FormatError(f"field of {n} values x {width} B runs past the band's end")
    raw = buf[pos:pos + size]
    if width == 0:
        vals = np.empty(2 * size, np.int64)
        vals[0::2] = raw & 0x0F
        vals[1::2] = raw >> 4
        return vals[:n], pos + size
    vals = np.zeros(n, np.int64)
    for j in range(width):
        vals |= raw[j * n:(j + 1) * n].astype(np.int64) << (8 * j)
    return vals, pos + size


def decode_segment(seg, shape, n_kept: int, n_modes: int, widths, bands,
                   disparity=None) -> dict:
    """Decode one sample's segment (§5) into the flat table arrays.

    Parameters
    ----------
    seg : bytes-like
        The decompressed bytes ``offset : offset + nbytes`` of the part.
    shape, n_kept, n_modes, widths, bands
        The sample's part columns ``shape`` ``[H, W]``, ``n_kept`` (P), ``n_modes``
        (M), ``widths`` ``[cs, ks, ns]`` and ``bands`` (§4).
    disparity : (H, W) float32, optional
        The sample's ground truth: mode 1's mean of each kept pixel (§5); without
        it, those means are the quiet NaN ``0x7FC00000``.

    Returns
    -------
    dict with ``valid`` bool (H, W), ``index`` int64 (P,) (flat ``y * W + x``,
    ascending), ``offsets`` int64 (P+1,), ``mu`` float32 (M,), ``count`` uint16 (M,).
    """
    buf = np.frombuffer(bytes(seg), np.uint8)
    H, W = (int(v) for v in shape)
    P, M = int(n_kept), int(n_modes)
    R = M - P
    cs, ks, ns = (int(v) for v in widths)
    bh, band_off, band_rest = (bands if isinstance(bands, tuple)
                               else decode_bands_column(bands))
    B = math.ceil(H / bh) if H else 0
    if cs != (2 if W <= 65536 else 4):
        raise FormatError(f"column width {cs} for W={W}")
    if band_off.shape != (B + 1,) or band_rest.shape != (B + 1,):
        raise FormatError(f"band directory of {band_off.shape[0]} / {band_rest.shape[0]} "
                          f"entries for {B} bands")
    if band_rest[0] != 0 or band_rest[B] != R:
        raise FormatError("band_rest must run from 0 to R")
    if buf.shape[0] != band_off[B] + 2 * R:
        raise FormatError(f"segment of {buf.shape[0]} bytes, the directory says "
                          f"{band_off[B] + 2 * R}")
    lo = buf[band_off[B]:band_off[B] + 2 * R]
    Wb = (W + 7) // 8

    valid = np.zeros((H, W), bool)
    index, ks_all, counts, rest_bits = [], [], [], []
    for b in range(B):
        y0 = b * bh
        nb = min(bh, H - y0)
        band = buf[band_off[b]:band_off[b + 1]]
        flags = int(band[0])
        pos = 1
        if flags & ~1:
            raise FormatError(f"band {b}: unknown flag bits {flags:#x}")
        if flags & 1:
            valid[y0:y0 + nb] = True
        else:
            bits = band[pos:pos + nb * Wb].reshape(nb, Wb)
            valid[y0:y0 + nb] = np.unpackbits(bits, axis=1)[:, :W].astype(bool)
            pos += nb * Wb
        rp, pos = _field(band, pos, nb + 1, 4)
        mp, pos = _field(band, pos, nb + 1, 4)
        Pb, Mb = int(rp[nb]), int(mp[nb])
        Rb = Mb - Pb
        if Rb != band_rest[b + 1] - band_rest[b]:
            raise FormatError(f"band {b}: {Rb} modes 2.., the directory says "
                              f"{band_rest[b + 1] - band_rest[b]}")
        col, pos = _field(band, pos, Pb, cs)
        kk, pos = _field(band, pos, Pb, ks)
        cnt, pos = _field(band, pos, Mb, ns)
        mhi, pos = _field(band, pos, Rb, 2)
        if pos != band.shape[0]:
            raise FormatError(f"band {b}: fields take {pos} bytes, the band has "
                              f"{band.shape[0]}")
        g0 = int(band_rest[b])  # first mode 2.. of the band, image-wide
        for r in range(nb):
            y = y0 + r
            # kept pixels of the row: undo the column steps
            xs = np.cumsum(col[rp[r]:rp[r + 1]])
            index.append(y * W + xs)
            # modes 2.. of the row: rest[r] = mp[r] - rp[r] before it; undo the XOR deltas
            a, e = int(mp[r] - rp[r]), int(mp[r + 1] - rp[r + 1])
            g = np.arange(g0 + a, g0 + e)
            bits = (lo[2 * g].astype(np.uint32) | lo[2 * g + 1].astype(np.uint32) << 8
                    | mhi[a:e].astype(np.uint32) << 16)
            rest_bits.append(np.bitwise_xor.accumulate(bits) if bits.size else bits)
        ks_all.append(kk)
        counts.append(cnt)

    index = np.concatenate(index).astype(np.int64) if index else np.zeros(0, np.int64)
    k = np.concatenate(ks_all) if ks_all else np.zeros(0, np.int64)
    count = np.concatenate(counts) if counts else np.zeros(0, np.int64)
    rest = np.concatenate(rest_bits) if rest_bits else np.zeros(0, np.uint32)
    if index.shape[0] != P or count.shape[0] != M or rest.shape[0] != R:
        raise FormatError(f"decoded {index.shape[0]} kept pixels / {count.shape[0]} modes, "
                          f"the part says {P} / {M}")
    if P and (np.any(k < 1) or k.sum() != M):
        raise FormatError("mode counts k must be >= 1 and sum to M")
    offsets = np.zeros(P + 1, np.int64)
    np.cumsum(k, out=offsets[1:])
    # mode 1 of each pixel from the ground truth (or NaN), then its modes 2.. in order
    mu_bits = np.empty(M, np.uint32)
    first = offsets[:-1]
    is_first = np.zeros(M, bool)
    is_first[first] = True
    mu_bits[~is_first] = rest
    if disparity is None:
        mu_bits[first] = MODE1_NAN
    else:
        d = np.asarray(disparity, np.float32).reshape(-1)
        mu_bits[first] = d[index].view(np.uint32)
    if P and (index.min() < 0 or index.max() >= H * W or np.any(np.diff(index) <= 0)
              or not valid.reshape(-1)[index].all()):
        raise FormatError("kept pixels must be valid, in range and ascending")
    return {"valid": valid, "index": index, "offsets": offsets,
            "mu": mu_bits.view(np.float32), "count": count.astype(np.uint16)}


# ----------------------------------------------------------------- containers
def _zstd_decompress(frame: bytes) -> bytes:
    import zstandard

    return zstandard.ZstdDecompressor().decompress(frame)


def _check_version(v, where) -> None:
    if str(v).split(".")[0] not in _READS:
        raise FormatError(f"{where}: format {v}; this reference decoder reads 3.x")


class RefStore:
    """A store read through docs/format.md §3-§7 (Zarr v3 directory or HDF5 file)."""

    def __init__(self, path):
        self.path = os.fspath(path)
        self._files = []
        if os.path.isdir(self.path):
            self.kind = "zarr"
            with open(os.path.join(self.path, "zarr.json"), "rb") as f:
                attrs = json.load(f)["attributes"]["gtcompile"]
            state = attrs.get("state", "manifest.json")
            with open(os.path.join(self.path, state), "rb") as f:
                self.state = json.load(f)
        else:
            import h5py

            self.kind = "hdf5"
            main = h5py.File(self.path, "r", locking=False)  # readers take no lock (§9)
            self._files.append(main)
            self.state = json.loads(bytes(main["manifest"][()]).decode("utf-8"))
            side = self.path + ".parts"
            sm = os.path.join(side, "manifest.json")
            if os.path.exists(sm):  # §7: which state is current
                with open(sm, "rb") as f:
                    s2 = json.load(f)
                gen = int(main.attrs["generation"])
                if int(s2.get("base_generation", -1)) == gen:
                    self.state = s2
                elif int(s2.get("base_generation", -1)) > gen:
                    raise FormatError(f"{self.path} was replaced while opened; open again")
            self._main = main
        if self.state.get("format") != "gtcompile-mode-store":
            raise FormatError(f"{self.path}: not a gtcompile mode store")
        _check_version(self.state["format_version"], self.path)
        self._meta: dict = {}

    # -------------------------------------------------------------- manifest
    def keys(self) -> list[str]:
        return sorted(self.state["samples"])

    @property
    def params(self) -> dict:
        return dict(self.state["params"])

    def locate(self, key: str) -> tuple[str, int]:
        name, slot = self.state["samples"][key]
        return str(name), int(slot)

    # ----------------------------------------------------------------- parts
    def _part_h5(self, name: str):
        import h5py

        entry = self.state["parts"][name]
        if self.kind == "hdf5" and entry.get("loc") == "side":
            f = h5py.File(os.path.join(self.path + ".parts", name + ".h5"), "r", locking=False)
            self._files.append(f)
            return f["parts"][name]
        return self._main["parts"][name]

    def part_meta(self, name: str) -> dict:
        """The part's metadata document (§4)."""
        if name not in self._meta:
            if self.kind == "zarr":
                with open(os.path.join(self.path, "parts", name, "zarr.json"), "rb") as f:
                    meta = json.load(f)["attributes"]["gtcompile_part"]
            else:
                meta = json.loads(bytes(self._part_h5(name)["meta"][()]).decode("utf-8"))
            if meta.get("format") != "gtcompile-mode-part":
                raise FormatError(f"part {name}: not a gtcompile part")
            _check_version(meta["format_version"], f"part {name}")
            self._meta[name] = meta
        return self._meta[name]

    def part_bytes(self, name: str, start: int, stop: int) -> bytes:
        """Bytes ``start:stop`` of the part's 1-D uint8 array (all of its chunks
        decompressed: a reference reader keeps it simple)."""
        if self.kind == "zarr":
            import zarr

            arr = zarr.open_array(os.path.join(self.path, "parts", name), mode="r")
            return bytes(np.asarray(arr[start:stop], np.uint8))
        g = self._part_h5(name)
        data = g["data"]
        if "index" not in g:  # an early writer's chunked, filtered dataset
            return bytes(np.asarray(data[start:stop], np.uint8))
        cb = int(data.attrs["chunk_bytes"])
        index = np.asarray(g["index"][()], np.int64)
        c0, c1 = start // cb, (stop + cb - 1) // cb
        out = b"".join(_zstd_decompress(bytes(np.asarray(data[o:o + n], np.uint8)))
                       for o, n in index[c0:c1])
        return out[start - c0 * cb: stop - c0 * cb]

    # ------------------------------------------------------------------ read
    def sample_columns(self, key: str) -> dict:
        name, slot = self.locate(key)
        cols = self.part_meta(name)["samples"]
        if cols["key"][slot] != key:
            raise FormatError(f"slot {slot} of part {name} does not hold {key!r}")
        return {c: v[slot] for c, v in cols.items()} | {"part": name}

    def segment(self, key: str) -> bytes:
        c = self.sample_columns(key)
        return self.part_bytes(c["part"], int(c["offset"]), int(c["offset"]) + int(c["nbytes"]))

    def read(self, key: str, disparity=None, *, verify: bool = True) -> dict:
        """The table of ``key`` (see :func:`decode_segment`); ``verify`` checks the
        segment's checksum first."""
        c = self.sample_columns(key)
        seg = self.part_bytes(c["part"], int(c["offset"]), int(c["offset"]) + int(c["nbytes"]))
        bands = decode_bands_column(c["bands"])
        if verify and segment_checksum(seg, *bands, kind=checksum_kind(c["checksum"])) \
                != c["checksum"]:
            raise FormatError(f"{key}: checksum mismatch")
        t = decode_segment(seg, c["shape"], c["n_kept"], c["n_modes"], c["widths"], bands,
                           disparity)
        t["shape"] = tuple(int(v) for v in c["shape"])
        return t

    def close(self) -> None:
        for f in self._files:
            f.close()
        self._files = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def open_store(path) -> RefStore:
    return RefStore(path)


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit("usage: reference_decoder.py STORE [KEY]")
    with open_store(sys.argv[1]) as s:
        if len(sys.argv) == 2:
            for k in s.keys():
                print(k, s.sample_columns(k)["shape"])
        else:
            t = s.read(sys.argv[2])
            k = np.diff(t["offsets"])
            print(f"{sys.argv[2]}: {t['shape'][0]}x{t['shape'][1]}, "
                  f"{int(t['valid'].sum())} valid, {t['index'].shape[0]} kept pixels, "
                  f"{t['mu'].shape[0]} modes, largest K {int(k.max()) if k.size else 1}")
