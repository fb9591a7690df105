"""Publishing a store's state in one atomic step, so that peers' readers never see half a commit.

What a zarr reader sees of a replay buffer is a handful of small files: the root ``.zattrs`` (our
episode records), every array's ``.zarray`` (its length) and ``meta/episode_ends``. A commit changes
all of them, and no file system replaces several files at once. So each of these files is a symbolic
link into one **generation**: ``.unit_collect/head`` is a link to ``.unit_collect/gen-<N>/``, which holds
the current copy of every published file under its own path, e.g.::

    replay_buffer.zarr/data/tactile_image/.zarray -> ../../.unit_collect/head/data/tactile_image/.zarray
    replay_buffer.zarr/.unit_collect/head         -> gen-000042

A publish writes ``gen-<N+1>/`` beside the current one and then replaces ``head`` (a rename of a new
link over the old one, atomic): at every instant, and after a crash at any point, every reader
resolves every published file in the same generation. Old generations are deleted afterwards. The
links are relative, so a copy of the ``.zarr`` directory (``cp -r``, ``rsync -a``) stays valid; tools
that copy file contents (``shutil.copytree``, zarr's ``copy_store``) copy what the links point at.

``.unit_collect`` is itself an empty zarr array (shape ``(0,)``), so zarr readers list it as an array
and never look inside (a plain folder would make zarr-python 3 warn on every listing of the root).

A file another tool wrote in place of a link (zarr-python replaces files by renaming) is taken over:
its content is copied into the current generation and the link restored, so nothing it wrote is lost.
On a file system without symbolic links (FAT, exFAT) the store falls back to replacing each file
atomically in turn (``.zattrs`` last); there a crash in the middle of a publish (about a millisecond)
can leave peers a mismatched view until the next ``open(mode="a")`` repairs it.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import uuid
from collections.abc import Mapping
from pathlib import Path

from unit_collect.core.store.chunks import PARTIAL_SUFFIX, array_meta, write_file_atomic

logger = logging.getLogger(__name__)

GENS_NAME = ".unit_collect"
HEAD_NAME = "head"
GEN_PREFIX = "gen-"
ZATTRS = ".zattrs"


def _gens_marker() -> bytes:
    return json.dumps(array_meta((0,), (1,), "uint8", None), indent=4).encode()


class Publisher:
    """Writes a store's published files (``{path relative to the .zarr: bytes}``) in one atomic step."""

    def __init__(self, zarr_dir: Path, *, durable: bool):
        self.zarr_dir = zarr_dir
        self.gens = zarr_dir / GENS_NAME
        self.durable = durable
        self._linked: bool | None = None  # None until known (a store not linked yet, read-only, ...)

    # ------------------------------------------------------------------ state
    @property
    def head(self) -> Path | None:
        """The current generation folder, or ``None`` if this store is not linked (yet)."""
        try:
            return self.gens / os.readlink(self.gens / HEAD_NAME)
        except OSError:
            return None

    def _generation(self, head: Path | None) -> int:
        return int(head.name[len(GEN_PREFIX) :]) if head is not None else -1

    def is_linked(self) -> bool:
        """True when this store publishes through generations (every store we created, and any other
        once it was written to on a file system that has symbolic links)."""
        return self.head is not None

    def link_for(self, rel: str) -> str:
        """The relative link target of published file ``rel``."""
        depth = rel.count("/")
        return "../" * depth + f"{GENS_NAME}/{HEAD_NAME}/{rel}"

    def published_path(self, rel: str, head: Path | None) -> Path:
        """Where published file ``rel`` is read as of generation ``head`` (a reader that resolves the head
        once reads one consistent state even while a writer publishes the next)."""
        if head is not None and self._is_our_link(rel):
            return head / rel
        return self.zarr_dir / rel

    def _is_our_link(self, rel: str) -> bool:
        path = self.zarr_dir / rel
        return path.is_symlink() and os.readlink(path) == self.link_for(rel)

    def all_linked(self, names: list[str]) -> bool:
        """True when every one of the published files ``names`` is our link (none taken over by others)."""
        return all(self._is_our_link(rel) for rel in names)

    def _symlinks_work(self) -> bool:
        if self._linked is None:
            probe = self.gens / f"probe.{uuid.uuid4().hex[:8]}{PARTIAL_SUFFIX}"
            try:
                os.symlink(HEAD_NAME, probe)
                probe.unlink()
                self._linked = True
            except OSError as exc:
                if exc.errno == errno.ENOSPC:
                    raise
                logger.warning(
                    "%s: this file system has no symbolic links; commits are published file by file "
                    "(a crash mid-publish can leave peers a mismatched view until the next repair)",
                    self.zarr_dir,
                )
                self._linked = False
        return self._linked

    # ------------------------------------------------------------------ publishing
    def publish(self, files: Mapping[str, bytes], *, link: bool = True) -> None:
        """Make ``files`` the published state. ``files`` names EVERY published file (a linked file left out
        stops resolving: that is how an array is withdrawn). ``link=False`` on a store not linked yet
        writes the files in place (a lone ``.zattrs`` change is atomic by itself)."""
        if not self.is_linked() and (not link or not self._setup()):
            self._publish_in_place(files)
            return
        head = self.head
        assert head is not None
        for rel in files:
            self._take_over(rel, head)
        new = self.gens / f"{GEN_PREFIX}{self._generation(head) + 1:06d}"
        shutil.rmtree(new, ignore_errors=True)
        for rel, data in files.items():
            path = new / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            write_file_atomic(path, data)
        if self.durable:
            os.sync()  # the generation (and every chunk before it) on disk before the link names it
        self._set_head(new.name)
        self.remove_stale()

    def _setup(self) -> bool:
        """Make the generations folder (an empty zarr array) and a first generation holding the files
        as they are; False if the file system has no symbolic links."""
        self.gens.mkdir(exist_ok=True)
        if not (self.gens / ".zarray").exists():
            write_file_atomic(self.gens / ".zarray", _gens_marker())
        if not self._symlinks_work():
            return False
        copied = self.gens / HEAD_NAME
        if copied.is_dir() and not copied.is_symlink():  # a copy that followed the links: plain files now
            shutil.rmtree(copied)
        first = self.gens / f"{GEN_PREFIX}{0:06d}"
        shutil.rmtree(first, ignore_errors=True)
        first.mkdir()
        self._set_head(first.name)
        return True

    def _take_over(self, rel: str, head: Path) -> None:
        """Turn published file ``rel`` into our link, keeping what it holds now (a file in place of the
        link, e.g. written by zarr-python, becomes the current generation's copy first)."""
        if self._is_our_link(rel):
            return
        path = self.zarr_dir / rel
        if path.is_file() and not path.is_symlink():
            target = head / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            write_file_atomic(target, path.read_bytes())
        path.parent.mkdir(parents=True, exist_ok=True)
        # A new array's link dangles until the publish: zarr sees no array there until then.
        tmp = path.with_name(f"{path.name}.{uuid.uuid4().hex[:12]}{PARTIAL_SUFFIX}")
        os.symlink(self.link_for(rel), tmp)
        os.replace(tmp, path)

    def _set_head(self, gen_name: str) -> None:
        tmp = self.gens / f"{HEAD_NAME}.{uuid.uuid4().hex[:12]}{PARTIAL_SUFFIX}"
        os.symlink(gen_name, tmp)
        os.replace(tmp, self.gens / HEAD_NAME)  # the commit point
        if self.durable:
            fd = os.open(self.gens, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)

    def _publish_in_place(self, files: Mapping[str, bytes]) -> None:
        """Replace each file atomically in turn, the root attributes (our commit point) last."""
        for rel in sorted(files, key=lambda r: (r == ZATTRS, r.startswith("meta/"), r)):
            path = self.zarr_dir / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            write_file_atomic(path, files[rel], fsync=self.durable and rel == ZATTRS)

    def remove_stale(self) -> int:
        """Delete generations other than the head and temporary links (left by a crash); returns how many."""
        head = self.head
        removed = 0
        try:
            names = os.listdir(self.gens)
        except FileNotFoundError:
            return 0
        for name in names:
            path = self.gens / name
            if name.startswith(GEN_PREFIX) and (head is None or name != head.name):
                shutil.rmtree(path, ignore_errors=True)
                removed += 1
            elif name.endswith(PARTIAL_SUFFIX):
                path.unlink(missing_ok=True)
                removed += 1
        return removed


def exchange_dirs(a: Path, b: Path) -> bool:
    """Swap two directories in one atomic step (Linux ``renameat2(RENAME_EXCHANGE)``); False where the
    system cannot (the caller then falls back to two renames)."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    rc = renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    return rc == 0
