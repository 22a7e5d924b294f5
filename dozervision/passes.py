"""A pass directory: one bulldozing pass's files kept together, and the pass redone from them.

A pass is scanned before and after, tracked while it runs, and compared; ``PASS_DIR`` holds it
all (docs/passes.md): the pre- and post-pass scan directories, the pose log, the difference's
pictures, the profile variables, and ``pass.json``, the manifest that makes it a pass
directory (:data:`MANIFEST_NAME`; its keys in :data:`MANIFEST_KEYS`). ``dozervision reprocess``,
``diff`` and ``aux`` accept a pass directory as a unit (:func:`read_pass`), so that a campaign of
passes is redone offline in one command.

The manifest names each entry (:data:`ENTRIES`: key -> default name; paths relative to the pass
directory), what produced it, the calibration files the pass was taken with, and which height
maps the difference and the variables were last computed from (``derived``: SHA-256 digests of
``pre/heightmap.npz``, ``post/heightmap.npz`` and the pose log, and the options used). An entry
computed from maps that have changed since is stale (:meth:`PassDir.stale`); ``reprocess``
redoes it, and a redo cut short leaves the record of the old pair, so that the next redo knows
the difference is not that of the new maps.

Every file is written through :mod:`dozervision.outputs`; every bad input is a one-line
:class:`~dozervision.errors.UserError` naming the path.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import os
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dozervision.errors import UserError, os_reason

if TYPE_CHECKING:
    from dozervision.laser.height_diff import HeightDiff
    from dozervision.laser.scan_pipeline import Event, ReprocessOptions
    from dozervision.profile.aux_run import AuxSummary

__all__ = [
    "ENTRIES",
    "MANIFEST_KEYS",
    "MANIFEST_NAME",
    "PASS_FORMAT",
    "PASS_VERSION",
    "DerivedDone",
    "PassDir",
    "aux_pass",
    "diff_pass",
    "file_digest",
    "input_kind",
    "is_pass_dir",
    "laid_out",
    "manifest_table",
    "pass_manifest",
    "read_pass",
    "read_passes",
    "redo_passes",
    "split_inputs",
    "write_manifest",
]

MANIFEST_NAME = "pass.json"
PASS_FORMAT = "dozervision-pass"
PASS_VERSION = 1
HEIGHTMAP = "heightmap.npz"
SCAN_MANIFEST = "manifest.json"

#: the entries of a pass directory: key in pass.json -> default name in the directory
ENTRIES: dict[str, str] = {
    "pre": "pre", "poses": "poses.csv", "post": "post", "diff": "diff", "aux": "aux.csv",
    "aux_plot": "aux.png", "pc1": "pc1.json", "truth": "truth.json", "report": "report.md",
}
#: the entries a pass directory must have (the rest are made from them, or optional)
REQUIRED = ("pre", "poses", "post")

#: pass.json's keys and what they hold (docs/passes.md shows this table)
MANIFEST_KEYS: dict[str, str] = {
    "format": f'`"{PASS_FORMAT}"`',
    "version": f"{PASS_VERSION}; a newer version is refused",
    "name": "the pass's name (its directory's name when written)",
    "created": "when the pass directory was written, ISO 8601 UTC",
    "entries": "entry key -> path relative to the pass directory: `pre`, `post` (scan "
               "directories, or height-map directories in a redo's copy), `poses` (pose log), "
               "`diff` (directory of the pictures), `aux`, `aux_plot`, and optionally `pc1`, "
               "`truth`, `report`",
    "produced_by": "entry key -> the command that wrote it",
    "inputs": "`laser`, `scan_camera`, `tracking_camera`, `rig`: the files the pass was taken "
              "with, relative to the pass directory (`reprocess PASS_DIR` uses `laser` unless "
              "`--laser`)",
    "derived": "`diff`, `aux`: the SHA-256 digests (16 hex digits) of `pre`, `post` "
               "heightmap.npz (and `poses`) they were computed from, and their `options`",
    "redo_of": "only in a copy `reprocess -o OUT` wrote: the pass directory it redid",
}


def file_digest(path: Path) -> str | None:
    """The first 16 hex digits of the SHA-256 of ``path``'s contents (None: unreadable)."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    except OSError:
        return None
    return h.hexdigest()[:16]


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def _rel(path: Path, directory: Path) -> str:
    return os.path.relpath(os.path.abspath(path), os.path.abspath(directory))


def pass_manifest(directory: Path, *, produced_by: Mapping[str, str] | None = None,
                  inputs: Mapping[str, Path | None] | None = None,
                  entries: Mapping[str, str] | None = None,
                  derived: Mapping[str, dict] | None = None,
                  redo_of: Path | None = None) -> dict:
    """pass.json's contents for ``directory`` (:data:`MANIFEST_KEYS`): ``entries`` default to
    :data:`ENTRIES` (those present, and every required one); ``inputs``' files are written
    relative to ``directory``."""
    names = dict(entries) if entries is not None else {
        k: n for k, n in ENTRIES.items() if k in REQUIRED or (directory / n).exists()}
    doc: dict[str, Any] = {
        "format": PASS_FORMAT, "version": PASS_VERSION,
        "name": Path(os.path.abspath(directory)).name, "created": _now(), "entries": names,
        "produced_by": dict(produced_by or {}),
        "inputs": {k: _rel(Path(v), directory) for k, v in (inputs or {}).items()
                   if v is not None},
        "derived": dict(derived or {}),
    }
    if redo_of is not None:
        doc["redo_of"] = _rel(redo_of, directory)
    return doc


def write_manifest(directory: Path, doc: dict) -> Path:
    """Write pass.json atomically into ``directory``."""
    from dozervision.outputs import write_text

    return write_text(directory / MANIFEST_NAME, json.dumps(doc, indent=1) + "\n")


@dataclasses.dataclass(frozen=True)
class PassDir:
    """A pass directory read (:func:`read_pass`): its ``directory``, ``manifest`` (pass.json's
    contents) and ``entries`` (key -> path)."""

    directory: Path
    manifest: dict
    entries: dict[str, Path]

    @property
    def name(self) -> str:
        return Path(os.path.abspath(self.directory)).name

    def entry(self, key: str) -> Path:
        """The path of entry ``key`` (its default name when pass.json does not list it)."""
        return self.entries.get(key, self.directory / ENTRIES[key])

    def heightmap(self, scan: str) -> Path:
        """``pre`` or ``post``'s height map file."""
        return self.entry(scan) / HEIGHTMAP

    def input_file(self, key: str) -> Path | None:
        """A file of pass.json's ``inputs`` (relative to the pass directory), or None."""
        v = self.manifest.get("inputs", {}).get(key)
        return None if not isinstance(v, str) else self.directory / v

    def current(self, what: str) -> dict:
        """The digests entry ``what`` (``diff`` or ``aux``) would be computed from now."""
        d = {"pre": file_digest(self.heightmap("pre")),
             "post": file_digest(self.heightmap("post"))}
        if what == "aux":
            d["poses"] = file_digest(self.entry("poses"))
        return d

    def stale(self, what: str) -> bool:
        """Whether entry ``what`` (``diff``, ``aux``) is missing from the record or was computed
        from other maps (or another pose log) than the pass holds now."""
        rec = self.manifest.get("derived", {}).get(what)
        if not isinstance(rec, dict):
            return True
        now = self.current(what)
        return any(rec.get(k) != v for k, v in now.items())

    def options(self, what: str) -> dict:
        """The options entry ``what`` was last computed with ({}: none recorded)."""
        rec = self.manifest.get("derived", {}).get(what)
        opts = rec.get("options") if isinstance(rec, dict) else None
        return dict(opts) if isinstance(opts, dict) else {}

    def with_derived(self, what: str, options: dict) -> PassDir:
        """This pass with entry ``what`` recorded as computed now, from the current maps, with
        ``options`` (not yet written: :meth:`save`)."""
        m = json.loads(json.dumps(self.manifest))
        m.setdefault("derived", {})[what] = {**self.current(what), "options": options}
        return dataclasses.replace(self, manifest=m)

    def save(self) -> Path:
        """Write pass.json."""
        return write_manifest(self.directory, self.manifest)


def is_pass_dir(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a directory with a pass.json, or laid out as one (:func:`laid_out`)."""
    return (Path(path) / MANIFEST_NAME).is_file() or laid_out(path)


def laid_out(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` holds a pass by the default names without a pass.json: ``pre/`` and
    ``post/`` scan directories (each with its manifest.json), as a rig's own pass leaves them
    (``scan --out PASS/pre``, ``track --log PASS/poses.csv``, ``scan --out PASS/post``). Such a
    directory is read as a pass of the default entries; its pass.json is written the first time
    a difference or the variables are recorded."""
    p = Path(path)
    return not (p / MANIFEST_NAME).exists() and not (p / SCAN_MANIFEST).exists() and all(
        (p / ENTRIES[k] / SCAN_MANIFEST).is_file() for k in ("pre", "post"))


def input_kind(path: str | os.PathLike[str]) -> str:
    """``"pass"`` (a directory with pass.json), ``"scan"`` (a directory with a scan's
    manifest.json) or a one-line :class:`UserError` saying what ``path`` is instead."""
    p = Path(path)
    if not p.exists():
        raise UserError(f"{p}: no such directory")
    if not p.is_dir():
        raise UserError(f"{p}: a file, not a scan or pass directory")
    if (p / MANIFEST_NAME).is_file() or laid_out(p):
        return "pass"
    if (p / SCAN_MANIFEST).is_file():
        return "scan"
    raise UserError(f"{p}: neither a scan directory (no {SCAN_MANIFEST}) nor a pass directory "
                    f"(no {MANIFEST_NAME}, and no pre/ and post/ scan directories)")


def _load(directory: Path) -> dict:
    path = directory / MANIFEST_NAME
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UserError(f"{path}: cannot read ({os_reason(exc)})") from None
    except ValueError as exc:
        raise UserError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != PASS_FORMAT:
        raise UserError(f"{path}: not a pass manifest (format is not {PASS_FORMAT!r})")
    v = doc.get("version")
    if not isinstance(v, int) or v < 1 or v > PASS_VERSION:
        raise UserError(f"{path}: pass manifest version {v!r}; this dozervision reads "
                        f"version {PASS_VERSION}")
    if not isinstance(doc.get("entries"), dict):
        raise UserError(f"{path}: no 'entries' object")
    return doc


def read_pass(path: str | os.PathLike[str], *, need_scans: bool = False,
              need: Sequence[str] = ("poses",)) -> PassDir:
    """Read the pass directory ``path``: its manifest and entries. The pre- and post-pass
    height maps must be there (with ``need_scans``: the scan directories, with their
    manifest.json), and each entry of ``need`` (the pose log unless told otherwise). A file,
    a directory that is neither a scan nor a pass, a bad pass.json and a missing entry are
    one-line :class:`UserError` s."""
    directory = Path(path)
    if input_kind(directory) != "pass":
        raise UserError(f"{directory}: a scan directory, not a pass directory (no "
                        f"{MANIFEST_NAME})")
    doc = _load(directory) if (directory / MANIFEST_NAME).is_file() else \
        pass_manifest(directory, produced_by={"pass": "laid out by hand (no pass.json yet)"})
    entries = {}
    for key, name in doc["entries"].items():
        if key in ENTRIES and isinstance(name, str) and name:
            entries[key] = directory / name
    p = PassDir(directory, doc, entries)
    manifest = directory / MANIFEST_NAME
    for scan in ("pre", "post"):
        if scan not in entries:
            raise UserError(f"{manifest}: the pass has no {scan}-pass scan ('{scan}' is not in "
                            "its entries); a pass needs both scans")
        d = p.entry(scan)
        if not d.is_dir():
            raise UserError(f"{d}: the pass's {scan}-pass scan is missing")
        if need_scans and not (d / SCAN_MANIFEST).is_file():
            raise UserError(f"{d}: the pass's {scan}-pass entry is not a scan directory (no "
                            f"{SCAN_MANIFEST}); a redo's copy holds maps only")
        if not need_scans and not p.heightmap(scan).is_file():
            raise UserError(f"{p.heightmap(scan)}: the pass's {scan}-pass height map is "
                            "missing (run `dozervision reprocess` on the pass first)")
    for key in need:
        if not p.entry(key).exists():
            raise UserError(f"{p.entry(key)}: the pass's entry '{key}' is missing")
    return p


def read_passes(paths: Sequence[str | os.PathLike[str]], **kw) -> list[PassDir]:
    """:func:`read_pass` (with ``kw``) of each path, all before any work."""
    return [read_pass(p, **kw) for p in paths]


def split_inputs(paths: Sequence[str | os.PathLike[str]]) -> str:
    """``"scan"`` or ``"pass"``: what every path of a command's list is; mixing the two, or a
    path that is neither, is a one-line :class:`UserError`."""
    kinds = [(Path(p), input_kind(p)) for p in paths]
    scans = [p for p, k in kinds if k == "scan"]
    passes = [p for p, k in kinds if k == "pass"]
    if scans and passes:
        raise UserError(f"{passes[0]} is a pass directory and {scans[0]} a scan directory: give "
                        "either scan directories or pass directories, not both")
    return "pass" if passes else "scan"


# --------------------------------------------------------------------------------------------
# The pass's difference and variables


def _diff_options(threshold_mm: float, measured_only: bool, align: bool) -> dict:
    return {"threshold_mm": float(threshold_mm), "measured_only": bool(measured_only),
            "align": bool(align)}


def diff_pass(p: PassDir, *, threshold_mm: float | None = None,
              measured_only: bool | None = None, align: bool | None = None,
              out: PassDir | None = None) -> tuple[HeightDiff, PassDir]:
    """``diff`` of the pass's pre- and post-pass maps into its ``diff/`` (``out``: into that
    pass's instead, e.g. a redo's copy), recorded in its pass.json. Options left None are the
    ones recorded for the pass's last diff (else ``diff``'s defaults). Returns the difference
    and the pass as recorded."""
    from dozervision.laser.height_diff import diff_height_maps

    rec = p.options("diff")
    opts = _diff_options(
        rec.get("threshold_mm", 0.0) if threshold_mm is None else threshold_mm,
        rec.get("measured_only", False) if measured_only is None else measured_only,
        rec.get("align", False) if align is None else align)
    target = out or p
    d = diff_height_maps(target.heightmap("pre"), target.heightmap("post"),
                         threshold_mm=opts["threshold_mm"], measured_only=opts["measured_only"],
                         picture_dir=target.entry("diff"), align=opts["align"])
    done = target.with_derived("diff", opts)
    done.save()
    return d, done


def aux_pass(p: PassDir, *, regions: str | None = None, method: str | None = None,
             rig: Path | None = None, plot: bool = True,
             out: PassDir | None = None) -> tuple[AuxSummary, PassDir]:
    """``aux`` on the pass: its pose log on its pre-pass map, z_b and z_c from its post-pass
    map, into its ``aux.csv`` and (``plot``) ``aux.png``; recorded in its pass.json (``out``:
    into that pass instead). Options left None are those of the last recorded run."""
    from dozervision.profile.aux_run import run_aux

    rec = p.options("aux")
    opts = {"regions": regions or rec.get("regions", "rotated"),
            "method": method or rec.get("method", "auto"),
            "rig": str(rig) if rig is not None else rec.get("rig")}
    target = out or p
    s = run_aux(target.heightmap("pre"), p.entry("poses"), target.entry("aux"),
                post=target.heightmap("post"), regions=opts["regions"], method=opts["method"],
                rig=opts["rig"], plot=target.entry("aux_plot") if plot else None)
    done = target.with_derived("aux", opts)
    done.save()
    return s, done


# --------------------------------------------------------------------------------------------
# reprocess PASS_DIR...


@dataclasses.dataclass(frozen=True)
class DerivedDone:
    """A pass's difference and variables were computed again (``diff``, ``aux``), or found up
    to date (both None)."""

    directory: Path
    diff: HeightDiff | None
    aux: AuxSummary | None


def _redo_copy(p: PassDir, out_root: Path) -> PassDir:
    """The pass directory ``reprocess -o OUT`` makes of ``p``, OUT/<pass name>/ (not written
    yet: :meth:`PassDir.save` once its maps are there): the maps in pre/ and post/, diff/,
    aux.csv, aux.png and a pass.json naming the original's pose log and the original. An
    earlier copy's record is kept (its maps may be up to date); a pass directory of its own
    there is refused."""
    d = out_root / p.name
    old = _load(d) if (d / MANIFEST_NAME).is_file() else None
    if old is not None and "redo_of" not in old:
        raise UserError(f"{d}: a pass directory of its own, not a copy `reprocess -o` wrote; "
                        "choose another -o")
    entries = {"pre": "pre", "post": "post", "poses": _rel(p.entry("poses"), d),
               "diff": "diff", "aux": "aux.csv", "aux_plot": "aux.png"}
    doc = pass_manifest(d, entries=entries,
                        produced_by={k: "dozervision reprocess -o" for k in entries
                                     if k != "poses"},
                        derived=old.get("derived") if old else None, redo_of=p.directory)
    doc["inputs"] = {k: _rel(p.directory / v, d) for k, v in p.manifest.get("inputs", {}).items()
                     if isinstance(v, str)}
    return PassDir(d, doc, {k: d / v for k, v in entries.items()})


def _laser_of(passes: Sequence[PassDir], options: ReprocessOptions) -> Path | None:
    """The laser file of the run: ``--laser``, else the one every pass names (they must agree)."""
    if options.laser is not None:
        return options.laser
    named = {}
    for p in passes:
        f = p.input_file("laser")
        if f is not None:
            named.setdefault(os.path.abspath(f), p.directory)
    if len(named) > 1:
        (a, pa), (b, pb) = list(named.items())[:2]
        raise UserError(f"{pa} and {pb} were taken with different laser files ({a}, {b}): "
                        "redo them apart, or pass --laser FILE")
    return Path(next(iter(named))) if named else None


def redo_passes(paths: Sequence[str | os.PathLike[str]], options: ReprocessOptions
                ) -> Iterator[Event | DerivedDone]:
    """``reprocess PASS_DIR...``: both scans of every pass through the reprocess engine
    (:func:`dozervision.laser.scan_pipeline.reprocess_scans`, one run over all the scans, so
    that the workers go from one to the next; ``force`` and the up-to-date check per scan),
    then each pass's difference and variables again where its maps changed, where they are
    stale (:meth:`PassDir.stale`) or with ``force``, with the options recorded for them.
    ``options.output``: the pass goes to OUT/<pass name>/ (:func:`_redo_copy`). Yields the
    engine's events, then a :class:`DerivedDone` per pass. Every pass is read and checked
    before any work starts."""
    from dozervision.laser.scan_pipeline import ScanDone, reprocess_scans

    passes = read_passes(paths, need_scans=True)
    seen: dict[str, Path] = {}
    for p in passes:
        key = p.name if options.output is not None else os.path.realpath(p.directory)
        if key in seen:
            where = options.output / p.name if options.output is not None else p.directory
            raise UserError(f"{seen[key]} and {p.directory} would both be redone into {where}"
                            + (": passes need distinct names with -o"
                               if options.output is not None else ""))
        seen[key] = p.directory
    opts = dataclasses.replace(options, laser=_laser_of(passes, options), output=None)
    targets = [p if options.output is None or _same_dir(options.output / p.name, p.directory)
               else _redo_copy(p, options.output) for p in passes]
    scans = [p.entry(s) for p in passes for s in ("pre", "post")]
    outs = [t.entry(s) for t in targets for s in ("pre", "post")]
    redone: set[str] = set()
    for ev in reprocess_scans(scans, opts, outputs=outs):
        if isinstance(ev, ScanDone):
            redone.add(os.path.abspath(ev.out))
        yield ev
    for p, t in zip(passes, targets, strict=True):
        if t is not p:
            t.save()  # the copy's pass.json, now that its maps are there
        t = read_pass(t.directory)
        changed = any(os.path.abspath(t.entry(s)) in redone for s in ("pre", "post"))
        if not (changed or options.force or t.stale("diff") or t.stale("aux")):
            yield DerivedDone(t.directory, None, None)
            continue
        # both maps are committed: the difference and the variables are of the new pair; the
        # record in pass.json follows each (a redo cut short leaves the other one stale)
        d, t = diff_pass(p, out=t)
        s, t = aux_pass(p, out=t)
        yield DerivedDone(t.directory, d, s)


def _same_dir(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def manifest_table() -> str:
    """pass.json's keys as the Markdown table of docs/passes.md."""
    rows = ["| key | meaning |", "|---|---|"]
    rows += [f"| `{k}` | {v} |" for k, v in MANIFEST_KEYS.items()]
    return "\n".join(rows)
