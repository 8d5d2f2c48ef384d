"""Schedule files: CSV, Parquet, JSON (with a JSON Schema) and a C header, each round-tripping
exactly and each carrying the content checksum ``sha256:<hex>`` of
:meth:`~dma_opt.hardware.schedule.Schedule.canonical_bytes`.  Reading recomputes the checksum
from what was read and refuses a file that does not match.

* **JSON** (``.json``): the document of :meth:`Schedule.to_document` plus ``"checksum"``; checked
  against ``schedule.schema.json`` (shipped with the package, :func:`json_schema`) by
  ``jsonschema`` before it is read.
* **CSV** (``.csv``): three comment lines ``# dma_opt-schedule v1``, ``# checksum: ...``,
  ``# meta: <canonical JSON>``, then a header ``step,t,A0,...,A{P-1}[,B0,...][,x,v]`` and one row
  per step; a mask cell is one ``0``/``1`` character per motor unit (motor unit 0 first), floats
  are written by their shortest exact representation.
* **Parquet** (``.parquet``, the ``parquet`` extra): the same columns (``step`` int64, ``t``,
  ``x``, ``v`` float64, masks as strings); the meta JSON and the checksum in the schema metadata
  under ``dma_opt.meta`` and ``dma_opt.checksum``.
* **C header** (``.h``): ``#define``\\ s for the counts, the control period, the CRC-32 of the packed
  mask array and the SHA-256 content checksum; the packed per-step masks (bit layout of
  :func:`~dma_opt.hardware.schedule.pack_masks`) and per-step ticks; and, in a trailing comment,
  the base64 of the rest of the document so that the header reads back exactly.

The functions here work on bytes; :func:`save_schedule` and :func:`load_schedule` add the path
(writing atomically with :mod:`dma_opt.io`).
"""

from __future__ import annotations

import base64
import csv
import hashlib
import io
import json
import os
import re
import zlib
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from dma_opt.errors import require
from dma_opt.hardware.errors import ScheduleFileError
from dma_opt.hardware.schedule import (
    CHAIN_NAMES,
    FORMAT_NAME,
    FORMAT_VERSION,
    Schedule,
    _canonical,
    pack_masks,
)

__all__ = [
    "FORMATS",
    "crc32",
    "dumps_schedule",
    "format_from_path",
    "json_schema",
    "load_schedule",
    "loads_schedule",
    "save_schedule",
]

FORMATS = ("json", "csv", "parquet", "header")
_EXT = {".json": "json", ".csv": "csv", ".parquet": "parquet", ".pq": "parquet", ".h": "header"}


def crc32(data: bytes) -> int:
    """CRC-32 (ISO-HDLC: poly 0x04C11DB7 reflected, init and final XOR 0xFFFFFFFF; the CRC of
    zlib, Ethernet and PNG) of ``data``.

    Computed by the standard library's :func:`zlib.crc32` (C).  The pure-Python ``crc`` package
    computes the same value (the tests check it against it) but takes about 100 us for a
    24-byte frame, i.e. 0.4 ms per acknowledged request on the wire path (two frames, each
    encoded once and decoded once), a tenth of a 10 ms control period.

    Parameters
    ----------
    data : bytes
        The bytes.
    """
    return zlib.crc32(data) & 0xFFFFFFFF


def format_from_path(path: str | os.PathLike[str]) -> str:
    """The format name of a file from its extension (``.json .csv .parquet .h``).

    Parameters
    ----------
    path : path-like
        The file name.

    Raises
    ------
    ScheduleFileError
        Unknown extension.
    """
    ext = Path(path).suffix.lower()
    if ext not in _EXT:
        raise ScheduleFileError(f"{path}: unknown schedule extension {ext!r}; use one of "
                                + ", ".join(sorted(_EXT)))
    return _EXT[ext]


def json_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of the JSON schedule format."""
    text = resources.files("dma_opt.hardware").joinpath("schedule.schema.json").read_text(
        encoding="utf-8")
    return json.loads(text)


def _check(schedule: Schedule, stored: str, source: str) -> Schedule:
    got = schedule.checksum()
    if stored != got:
        raise ScheduleFileError(
            f"{source}: content does not match its checksum (stored {stored}, content hashes to "
            f"{got}); the file was changed after it was written, refusing it")
    return schedule


def _f(v: float) -> str:
    return repr(float(v))


# --- JSON -------------------------------------------------------------------------------------
def _dumps_json(s: Schedule) -> bytes:
    doc = s.to_document()
    doc = {"checksum": s.checksum(), **doc}
    return (json.dumps(doc, indent=1, allow_nan=False, sort_keys=True) + "\n").encode("utf-8")


def _loads_json(data: bytes, source: str) -> Schedule:
    try:
        doc = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ScheduleFileError(f"{source}: not valid JSON: {exc}") from None
    jsonschema = require("jsonschema", "hardware", "reading JSON schedules")
    try:
        jsonschema.validate(doc, json_schema())
    except jsonschema.ValidationError as exc:
        where = "/".join(str(p) for p in exc.absolute_path) or "(top)"
        raise ScheduleFileError(f"{source}: does not follow the schedule JSON Schema at {where}: "
                                f"{exc.message}") from None
    stored = doc.pop("checksum")
    return _check(Schedule.from_document(doc, source), stored, source)


# --- CSV --------------------------------------------------------------------------------------
def _columns(s: Schedule) -> list[str]:
    C, P, _ = s.shape
    cols = ["step", "t"] + [f"{CHAIN_NAMES[c]}{i}" for c in range(C) for i in range(P)]
    return cols + (["x", "v"] if s.has_predicted else [])


def _dumps_csv(s: Schedule) -> bytes:
    buf = io.StringIO()
    buf.write(f"# {FORMAT_NAME} v{FORMAT_VERSION}\n")
    buf.write(f"# checksum: {s.checksum()}\n")
    buf.write(f"# meta: {_canonical(s.meta()).decode('ascii')}\n")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(_columns(s))
    for k in range(s.n_steps):
        row = [str(k), _f(s.times[k])]
        row += [m for chain in s.mask_strings(k) for m in chain]
        if s.has_predicted:
            row += [_f(s.predicted_x[k]), _f(s.predicted_v[k])]  # type: ignore[index]
        w.writerow(row)
    return buf.getvalue().encode("utf-8")


def _loads_csv(data: bytes, source: str) -> Schedule:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScheduleFileError(f"{source}: not UTF-8 text: {exc}") from None
    lines = text.splitlines()
    if len(lines) < 4 or lines[0].strip() != f"# {FORMAT_NAME} v{FORMAT_VERSION}":
        raise ScheduleFileError(f"{source}: not a {FORMAT_NAME} v{FORMAT_VERSION} CSV file (first"
                                f" line {lines[0][:60]!r})" if lines else f"{source}: empty file")
    m1 = re.fullmatch(r"# checksum: (\S+)", lines[1].strip())
    m2 = re.fullmatch(r"# meta: (.*)", lines[2].strip())
    if not m1 or not m2:
        raise ScheduleFileError(f"{source}: lines 2-3 must be '# checksum: ...' and '# meta: ...'")
    try:
        meta = json.loads(m2.group(1))
    except json.JSONDecodeError as exc:
        raise ScheduleFileError(f"{source}: meta line is not JSON: {exc}") from None
    rows = list(csv.reader(lines[3:]))
    header = rows[0]
    try:
        C, P, _ = (int(v) for v in meta["shape"])
        has_pred = bool(meta["has_predicted"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ScheduleFileError(f"{source}: meta lacks shape/has_predicted: {exc}") from None
    want = ["step", "t"] + [f"{CHAIN_NAMES[c]}{i}" for c in range(C) for i in range(P)]
    want += ["x", "v"] if has_pred else []
    if header != want:
        raise ScheduleFileError(f"{source}: header must be {','.join(want)} but is "
                                f"{','.join(header)}")
    steps = []
    for r, row in enumerate(rows[1:]):
        where = f"{source}: data row {r + 1}"
        if len(row) != len(want):
            raise ScheduleFileError(f"{where}: {len(row)} cells but the header has {len(want)}")
        if row[0] != str(r):
            raise ScheduleFileError(f"{where}: step must be {r} but is {row[0]!r}")
        try:
            st: dict[str, Any] = {"t": float(row[1])}
            if has_pred:
                st["x"], st["v"] = float(row[-2]), float(row[-1])
        except ValueError as exc:
            raise ScheduleFileError(f"{where}: {exc}") from None
        cells = row[2: 2 + C * P]
        st["masks"] = [cells[c * P:(c + 1) * P] for c in range(C)]
        steps.append(st)
    doc = {**meta, "steps": steps}
    return _check(Schedule.from_document(doc, source), m1.group(1), source)


# --- Parquet ----------------------------------------------------------------------------------
def _dumps_parquet(s: Schedule) -> bytes:
    pa = require("pyarrow", "parquet", "Parquet schedules")
    pq = require("pyarrow.parquet", "parquet", "Parquet schedules")
    C, P, _ = s.shape
    cols: dict[str, Any] = {"step": pa.array(np.arange(s.n_steps), pa.int64()),
                            "t": pa.array(s.times, pa.float64())}
    strings = [s.mask_strings(k) for k in range(s.n_steps)]
    for c in range(C):
        for i in range(P):
            cols[f"{CHAIN_NAMES[c]}{i}"] = pa.array([m[c][i] for m in strings], pa.string())
    if s.has_predicted:
        cols["x"] = pa.array(s.predicted_x, pa.float64())
        cols["v"] = pa.array(s.predicted_v, pa.float64())
    table = pa.table(cols)
    table = table.replace_schema_metadata({b"dma_opt.meta": _canonical(s.meta()),
                                           b"dma_opt.checksum": s.checksum().encode("ascii")})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()


def _loads_parquet(data: bytes, source: str) -> Schedule:
    pa = require("pyarrow", "parquet", "Parquet schedules")
    pq = require("pyarrow.parquet", "parquet", "Parquet schedules")
    try:
        table = pq.read_table(pa.BufferReader(data))
    except (pa.ArrowException, OSError) as exc:
        raise ScheduleFileError(f"{source}: not a readable Parquet file: {exc}") from None
    md = table.schema.metadata or {}
    if b"dma_opt.meta" not in md or b"dma_opt.checksum" not in md:
        raise ScheduleFileError(f"{source}: Parquet file lacks the dma_opt.meta and "
                                "dma_opt.checksum schema metadata")
    meta = json.loads(md[b"dma_opt.meta"].decode("utf-8"))
    try:
        C, P, _ = (int(v) for v in meta["shape"])
        has_pred = bool(meta["has_predicted"])
        cols = {name: table.column(name).to_pylist() for name in table.column_names}
        K = len(cols["t"])
        names = [f"{CHAIN_NAMES[c]}{i}" for c in range(C) for i in range(P)]
        steps = []
        for k in range(K):
            if cols["step"][k] != k:
                raise ScheduleFileError(f"{source}: row {k}: step is {cols['step'][k]}")
            st: dict[str, Any] = {"t": cols["t"][k],
                                  "masks": [[cols[names[c * P + i]][k] for i in range(P)]
                                            for c in range(C)]}
            if has_pred:
                st["x"], st["v"] = cols["x"][k], cols["v"][k]
            steps.append(st)
    except KeyError as exc:
        raise ScheduleFileError(f"{source}: Parquet file lacks column or key {exc}") from None
    doc = {**meta, "steps": steps}
    return _check(Schedule.from_document(doc, source), md[b"dma_opt.checksum"].decode(), source)


# --- C header ---------------------------------------------------------------------------------
def _dumps_header(s: Schedule) -> bytes:
    C, P, N = s.shape
    period_us = s.control_period * 1e6
    if abs(period_us - round(period_us)) > 1e-6:
        raise ScheduleFileError(f"the C header needs a control period of whole microseconds but "
                                f"it is {s.control_period!r} s")
    ticks = np.round((s.times - s.times[0]) / s.control_period).astype(np.int64)
    packed = [pack_masks(s.masks[k]) for k in range(s.n_steps)]
    nbytes = len(packed[0])
    crc = crc32(b"".join(packed))
    rest = s.to_document()
    for st in rest["steps"]:
        del st["masks"]
    blob = base64.b64encode(_canonical(rest)).decode("ascii")
    out = [
        (f"/* dma_opt pattern schedule ({FORMAT_NAME} v{FORMAT_VERSION}), made by dma_opt "
         f"{s.tool_version}."),
        (f" * controller: {_c_comment(s.controller)}; source: {_c_comment(s.source)}; "
         f"{s.n_steps} steps; actuator {s.actuator_hash[:16]}."),
        (" * Step k starts at DMA_FIRST_STEP_US + dma_schedule_tick[k] * DMA_CONTROL_PERIOD_US"
         " (us from the run start)"),
        (" * and holds dma_schedule_masks[k] until the next step; after the last step every "
         "solenoid goes off."),
        (" * Bit b = (c * DMA_N_UNITS + i) * DMA_N_MOTOR_UNITS + j (chain c, unit i, motor unit j)"
         " is bit b % 8"),
        (" * (least significant first) of byte b / 8; 1 = solenoid on.  DMA_SCHEDULE_CRC32 is "
         "the CRC-32"),
        (" * (ISO-HDLC, as zlib.crc32) of the DMA_N_STEPS * DMA_MASK_BYTES bytes of "
         "dma_schedule_masks in order."),
        " */",
        "#ifndef DMA_SCHEDULE_H",
        "#define DMA_SCHEDULE_H",
        "#include <stdint.h>",
        f"#define DMA_SCHEDULE_FORMAT_VERSION {FORMAT_VERSION}",
        f"#define DMA_N_CHAINS {C}",
        f"#define DMA_N_UNITS {P}",
        f"#define DMA_N_MOTOR_UNITS {N}",
        f"#define DMA_N_STEPS {s.n_steps}",
        f"#define DMA_MASK_BYTES {nbytes}",
        f"#define DMA_CONTROL_PERIOD_US {round(period_us)}u",
        f"#define DMA_FIRST_STEP_US {round(s.times[0] * 1e6)}u",
        f"#define DMA_SCHEDULE_CRC32 0x{crc:08X}u",
        f'#define DMA_SCHEDULE_SHA256 "{s.checksum()}"',
        "static const uint8_t dma_schedule_masks[DMA_N_STEPS][DMA_MASK_BYTES] = {",
    ]
    for k, b in enumerate(packed):
        out.append("  {" + ", ".join(f"0x{x:02X}" for x in b) + "}," + f" /* {k} */")
    out.append("};")
    out.append("static const uint32_t dma_schedule_tick[DMA_N_STEPS] = {")
    for i in range(0, s.n_steps, 12):
        out.append("  " + ", ".join(f"{int(t)}u" for t in ticks[i:i + 12]) + ",")
    out.append("};")
    out.append("#endif /* DMA_SCHEDULE_H */")
    out.append("/* dma_opt-document (base64 of the canonical JSON of the schedule without its "
               "masks; read back by dma_opt):")
    for i in range(0, len(blob), 96):
        out.append(" * " + blob[i:i + 96])
    out.append(" */")
    return ("\n".join(out) + "\n").encode("ascii")


def _c_comment(text: str) -> str:
    return text.replace("*/", "* /").encode("ascii", "replace").decode("ascii")


def _loads_header(data: bytes, source: str) -> Schedule:
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise ScheduleFileError(f"{source}: a schedule header is ASCII text") from None
    defs = dict(re.findall(r"^#define (DMA_\w+) (.+)$", text, flags=re.MULTILINE))
    need = ("DMA_N_CHAINS", "DMA_N_UNITS", "DMA_N_MOTOR_UNITS", "DMA_N_STEPS", "DMA_MASK_BYTES",
            "DMA_SCHEDULE_CRC32", "DMA_SCHEDULE_SHA256", "DMA_CONTROL_PERIOD_US")
    missing = [d for d in need if d not in defs]
    if missing:
        raise ScheduleFileError(f"{source}: not a dma_opt schedule header (missing "
                                f"{', '.join(missing)})")
    try:
        C, P, N, K, nb = (int(defs[d]) for d in need[:5])
        crc_stored = int(defs["DMA_SCHEDULE_CRC32"].rstrip("uU"), 16)
    except ValueError as exc:
        raise ScheduleFileError(f"{source}: malformed #define: {exc}") from None
    sha = defs["DMA_SCHEDULE_SHA256"].strip().strip('"')
    body = re.search(r"dma_schedule_masks\[DMA_N_STEPS\]\[DMA_MASK_BYTES\] = \{(.*?)\n\};", text,
                     flags=re.DOTALL)
    m_doc = re.search(r"/\* dma_opt-document[^\n]*\n(.*?)\*/", text, flags=re.DOTALL)
    if not body or not m_doc:
        raise ScheduleFileError(f"{source}: lacks the mask array or the dma_opt-document comment")
    rows = re.findall(r"\{([^{}]*)\}", body.group(1))
    if len(rows) != K:
        raise ScheduleFileError(f"{source}: DMA_N_STEPS = {K} but the mask array has {len(rows)}"
                                " rows")
    packed = []
    for k, r in enumerate(rows):
        vals = [int(v, 16) for v in re.findall(r"0x([0-9A-Fa-f]{1,2})", r)]
        if len(vals) != nb:
            raise ScheduleFileError(f"{source}: mask row {k} has {len(vals)} bytes, not "
                                    f"DMA_MASK_BYTES = {nb}")
        packed.append(bytes(vals))
    crc = crc32(b"".join(packed))
    if crc != crc_stored:
        raise ScheduleFileError(f"{source}: the mask array's CRC-32 is 0x{crc:08X} but "
                                f"DMA_SCHEDULE_CRC32 is 0x{crc_stored:08X}; refusing it")
    try:
        blob = "".join(line.strip().lstrip("*").strip() for line in m_doc.group(1).splitlines())
        doc = json.loads(base64.b64decode(blob, validate=True).decode("ascii"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise ScheduleFileError(f"{source}: the dma_opt-document comment is corrupt: {exc}"
                                ) from None
    from dma_opt.hardware.schedule import unpack_masks

    if tuple(doc.get("shape", ())) != (C, P, N) or len(doc.get("steps", ())) != K:
        raise ScheduleFileError(f"{source}: the #defines (C, P, N, K) = {(C, P, N, K)} disagree "
                                "with the document comment")
    try:
        for k, st in enumerate(doc["steps"]):
            m = unpack_masks(packed[k], (C, P, N))
            st["masks"] = [["".join("1" if b else "0" for b in u) for u in ch] for ch in m]
    except Exception as exc:  # noqa: BLE001 - any malformed content is a file error
        raise ScheduleFileError(f"{source}: {exc}") from None
    schedule = _check(Schedule.from_document(doc, source), sha, source)
    _check_header_code(text, schedule, source)
    return schedule


def _code_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) of the C code a firmware compiles: ``#ifndef`` .. ``#endif``."""
    lines = text.splitlines()
    try:
        a = next(i for i, ln in enumerate(lines) if ln.startswith("#ifndef DMA_SCHEDULE_H"))
        b = next(i for i in range(a, len(lines)) if lines[i].startswith("#endif"))
    except StopIteration:
        return []
    return [(i + 1, lines[i]) for i in range(a, b + 1)]


def _check_header_code(text: str, schedule: Schedule, source: str) -> None:
    """Refuse a header whose C code is not what dma_opt writes for the schedule it carries.

    The checksums cover the document comment (times, provenance) and the mask array; the
    firmware, though, plays the ``#define``s and the tick array.  Writing the header again from
    the schedule that was read and comparing the code line by line catches an edited period,
    first step or tick (which the document would silently undo on a read back).
    """
    from itertools import zip_longest

    got = _code_lines(text)
    want = [ln for _, ln in _code_lines(_dumps_header(schedule).decode("ascii"))]
    end = got[-1][0] + 1 if got else 1
    for g, w in zip_longest(got, want, fillvalue=None):
        n, g_text = g if g is not None else (end, "(the end of the code)")
        if g_text != w:
            w_text = w if w is not None else "(the end of the code)"
            raise ScheduleFileError(
                f"{source}: line {n} reads {g_text.strip()[:80]!r} but the schedule the file "
                f"carries (checksum {schedule.checksum()[:15]}...) makes {w_text.strip()[:80]!r}"
                " there: the code a firmware plays was edited; refusing it")


# --- dispatch ---------------------------------------------------------------------------------
_DUMPS = {"json": _dumps_json, "csv": _dumps_csv, "parquet": _dumps_parquet,
          "header": _dumps_header}
_LOADS = {"json": _loads_json, "csv": _loads_csv, "parquet": _loads_parquet,
          "header": _loads_header}


def dumps_schedule(schedule: Schedule, fmt: str) -> bytes:
    """The file content of ``schedule`` in format ``fmt`` (one of :data:`FORMATS`).

    Parameters
    ----------
    schedule : Schedule
        The schedule.
    fmt : {"json", "csv", "parquet", "header"}
        The format.

    Returns
    -------
    bytes
    """
    if fmt not in _DUMPS:
        raise ScheduleFileError(f"fmt must be one of {', '.join(FORMATS)} but is {fmt!r}")
    return _DUMPS[fmt](schedule)


def loads_schedule(data: bytes, fmt: str, source: str = "<bytes>") -> Schedule:
    """Read a schedule from file content, refusing it unless it matches its checksum.

    Parameters
    ----------
    data : bytes
        The file content.
    fmt : {"json", "csv", "parquet", "header"}
        The format.
    source : str
        What to call the content in error messages (the path).

    Returns
    -------
    Schedule

    Raises
    ------
    ScheduleFileError
        Malformed content, or content that does not hash to its stored checksum.
    """
    if fmt not in _LOADS:
        raise ScheduleFileError(f"fmt must be one of {', '.join(FORMATS)} but is {fmt!r}")
    return _LOADS[fmt](bytes(data), source)


def save_schedule(schedule: Schedule, path: str | os.PathLike[str], fmt: str | None = None
                  ) -> Path:
    """Write ``schedule`` to ``path`` atomically (format from the extension unless ``fmt``).

    Parameters
    ----------
    schedule : Schedule
        The schedule.
    path : path-like
        Destination.
    fmt : str, optional
        Format (default from the extension).
    """
    from dma_opt.io import write_bytes_atomic

    return write_bytes_atomic(path, dumps_schedule(schedule, fmt or format_from_path(path)))


def load_schedule(path: str | os.PathLike[str], fmt: str | None = None) -> Schedule:
    """Read a schedule file (format from the extension unless ``fmt``); see
    :func:`loads_schedule`.

    Parameters
    ----------
    path : path-like
        The file.
    fmt : str, optional
        Format (default from the extension).
    """
    from dma_opt.io import check_input_file

    p = check_input_file(path, "schedule file", ScheduleFileError)
    return loads_schedule(p.read_bytes(), fmt or format_from_path(p), str(p))


def file_checksum(data: bytes) -> str:
    """SHA-256 of raw bytes (for logs: which file exactly was executed).

    Parameters
    ----------
    data : bytes
        The file content.
    """
    return "sha256:" + hashlib.sha256(data).hexdigest()
