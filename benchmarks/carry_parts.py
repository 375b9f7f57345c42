"""A file too large for one device call, carried in parts over successive calls and joined on the machine.

    python benchmarks/carry_parts.py split FILE DIR [--part-mib 48]   # here: DIR/index.json + DIR/part-000 ...
    python benchmarks/carry_parts.py stash DIR STASH                  # there, each call: the parts DIR holds -> STASH
    python benchmarks/carry_parts.py status STASH                     # which parts STASH has, which are missing
    python benchmarks/carry_parts.py join STASH OUT_DIR               # there, last: OUT_DIR/<the file's name>

A device call carries at most 64 MiB of tree, so a 150 MB wheel (warp-lang) cannot travel whole. `split` cuts it into
parts of `--part-mib` MiB and writes `index.json` (the file's name, size and sha256, each part's size and sha256).
Each call carries `index.json` and one or more parts (`carry: [DIR/index.json, DIR/part-001]`) and runs `stash`,
which verifies what arrived and copies it into STASH, a folder on the machine that lives while the machine is warm
(`/tmp/...`). `join` checks that every part is there and intact, concatenates them and verifies the whole file's
sha256 before it renames the result into place; it never overwrites a different file. Every failure is one line
naming the part or file and what was expected. Standard library only: it runs before anything is installed.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

INDEX = "index.json"
_CHUNK = 1 << 20


class PartsError(Exception):
    """A part or index that is missing, corrupt or inconsistent; the message names it."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(_CHUNK):
            h.update(block)
    return h.hexdigest()


def _part_name(i: int) -> str:
    return f"part-{i:03d}"


def split(file: Path, out_dir: Path, part_mib: float = 48) -> dict:
    """Cut `file` into parts of `part_mib` MiB in `out_dir` with an index; returns the index."""
    if not file.is_file():
        raise PartsError(f"split: {file} is not a file")
    if part_mib <= 0:
        raise PartsError(f"split: --part-mib must be > 0, got {part_mib}")
    part_bytes = int(part_mib * (1 << 20))
    out_dir.mkdir(parents=True, exist_ok=True)
    if any(out_dir.iterdir()):
        raise PartsError(f"split: {out_dir} is not empty; give a fresh folder")
    parts = []
    with file.open("rb") as f:
        i = 0
        while block := f.read(part_bytes):
            path = out_dir / _part_name(i)
            path.write_bytes(block)
            parts.append({"name": path.name, "size": len(block), "sha256": hashlib.sha256(block).hexdigest()})
            i += 1
    index = {"name": file.name, "size": file.stat().st_size, "sha256": _sha256(file), "parts": parts}
    (out_dir / INDEX).write_text(json.dumps(index, indent=1) + "\n")
    return index


def read_index(folder: Path) -> dict:
    path = folder / INDEX
    if not path.is_file():
        raise PartsError(f"{path}: no index (expected the {INDEX} that `split` wrote)")
    try:
        index = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise PartsError(f"{path}: not JSON ({e})") from None
    for key in ("name", "size", "sha256", "parts"):
        if key not in index:
            raise PartsError(f"{path}: field {key!r} missing")
    if Path(index["name"]).name != index["name"] or index["name"] in ("", ".", ".."):
        raise PartsError(f"{path}: field 'name' must be a plain file name, got {index['name']!r}")
    for j, p in enumerate(index["parts"]):
        if not isinstance(p, dict) or set(p) != {"name", "size", "sha256"} or p["name"] != _part_name(j):
            raise PartsError(f"{path}: parts[{j}] must be {{name: {_part_name(j)!r}, size, sha256}}, got {p!r}")
    if sum(p["size"] for p in index["parts"]) != index["size"]:
        raise PartsError(f"{path}: the parts' sizes do not add up to the file's {index['size']} bytes")
    return index


def _check_part(path: Path, part: dict) -> None:
    size = path.stat().st_size
    if size != part["size"]:
        raise PartsError(f"{path}: {size} bytes, expected {part['size']} (a part cut short in transfer?)")
    if _sha256(path) != part["sha256"]:
        raise PartsError(f"{path}: sha256 differs from the index's {part['sha256'][:12]}… (corrupt part)")


def stash(src: Path, dest: Path) -> list[str]:
    """Verify the parts `src` holds and copy them (and the index) into `dest`; returns the names copied.
    An index in `dest` that names another file is an error, not replaced."""
    index = read_index(src)
    dest.mkdir(parents=True, exist_ok=True)
    if (dest / INDEX).exists():
        held = read_index(dest)
        if (held["name"], held["sha256"]) != (index["name"], index["sha256"]):
            raise PartsError(
                f"{dest / INDEX}: holds parts of {held['name']} ({held['sha256'][:12]}…), not of {index['name']} "
                f"({index['sha256'][:12]}…); stash into another folder"
            )
    else:
        shutil.copyfile(src / INDEX, dest / INDEX)
    copied = []
    for part in index["parts"]:
        path = src / part["name"]
        if not path.exists():
            continue
        _check_part(path, part)
        tmp = dest / f".{part['name']}.tmp"
        shutil.copyfile(path, tmp)
        os.replace(tmp, dest / part["name"])
        copied.append(part["name"])
    if not copied:
        raise PartsError(f"{src}: none of the {len(index['parts'])} parts of {index['name']} is here")
    return copied


def missing(stash_dir: Path) -> list[str]:
    """The parts the stash lacks (or holds cut short); sizes only, `join` checks the hashes."""
    index = read_index(stash_dir)
    out = []
    for part in index["parts"]:
        path = stash_dir / part["name"]
        if not path.is_file() or path.stat().st_size != part["size"]:
            out.append(part["name"])
    return out


def join(stash_dir: Path, out_dir: Path) -> Path:
    """The whole file in `out_dir`, from every part of the stash, verified; returns its path."""
    index = read_index(stash_dir)
    lacking = missing(stash_dir)
    if lacking:
        raise PartsError(f"{stash_dir}: {len(lacking)} of {len(index['parts'])} parts missing: {', '.join(lacking)}")
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / index["name"]
    if target.exists():
        if _sha256(target) == index["sha256"]:
            return target
        raise PartsError(f"{target}: exists and differs from the joined file; move it away first")
    tmp = out_dir / f".{index['name']}.tmp"
    h = hashlib.sha256()
    with tmp.open("wb") as out:
        for part in index["parts"]:
            path = stash_dir / part["name"]
            block = path.read_bytes()
            if hashlib.sha256(block).hexdigest() != part["sha256"]:
                tmp.unlink()
                raise PartsError(f"{path}: sha256 differs from the index's {part['sha256'][:12]}… (corrupt part)")
            h.update(block)
            out.write(block)
    if h.hexdigest() != index["sha256"]:
        tmp.unlink()
        raise PartsError(f"{target}: the joined parts' sha256 differs from the index's {index['sha256'][:12]}…")
    os.replace(tmp, target)
    return target


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("split", help="cut a file into parts with an index")
    p.add_argument("file", type=Path)
    p.add_argument("dir", type=Path)
    p.add_argument("--part-mib", type=float, default=48)
    p = sub.add_parser("stash", help="verify the parts a folder holds and copy them into the stash")
    p.add_argument("dir", type=Path)
    p.add_argument("stash", type=Path)
    p = sub.add_parser("status", help="which parts the stash has")
    p.add_argument("stash", type=Path)
    p = sub.add_parser("join", help="join a complete stash into OUT_DIR/<name>")
    p.add_argument("stash", type=Path)
    p.add_argument("out_dir", type=Path)
    args = parser.parse_args(argv)
    try:
        if args.command == "split":
            index = split(args.file, args.dir, args.part_mib)
            print(f"split {index['name']} ({index['size']} bytes) into {len(index['parts'])} parts in {args.dir}")
        elif args.command == "stash":
            copied = stash(args.dir, args.stash)
            lacking = missing(args.stash)
            print(f"stashed {', '.join(copied)} in {args.stash}; still missing: {', '.join(lacking) or 'none'}")
        elif args.command == "status":
            index = read_index(args.stash)
            lacking = missing(args.stash)
            have = len(index["parts"]) - len(lacking)
            print(f"{index['name']}: {have} of {len(index['parts'])} parts; missing: {', '.join(lacking) or 'none'}")
        else:
            print(f"joined {join(args.stash, args.out_dir)} (sha256 verified)")
    except PartsError as e:
        print(f"carry_parts: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
