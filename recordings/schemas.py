"""Schemas of the recording's channels: packed CDR structs with an OMG IDL schema, and JSON with a jsonschema.

Packed channels (the 1 kHz bulk signals)
----------------------------------------
Many signals sampled at the same instant go into ONE message: a flat struct of fixed fields and fixed-size
arrays of primitives (``f8 f4 i1 u1 i2 u2 i4 u4 i8 u8 bool``). The wire format is plain CDR (XCDR1),
little-endian, as ROS 2 and Foxglove read it:

* a 4-byte encapsulation header ``00 01 00 00`` (CDR_LE);
* then the members in declaration order, each primitive aligned to its own size (8 for f8/i8/u8) counted
  from the first byte *after* the header; fixed arrays are their elements back to back (no length prefix),
  aligned like one element; no padding at the end.

The schema record is ``encoding="omgidl"``, ``name="<module>::<Struct>"`` (the globally scoped name of the
root type, as the MCAP registry asks) and the IDL text below; the channel's message encoding is ``cdr``.
Foxglove decodes such channels natively (its omgidl parser reads ``double``, ``float``, ``int8`` ..
``uint64``, ``boolean`` and ``T name[N]``).

The layout is a numpy structured dtype with explicit offsets, so a whole recording of a channel decodes
with one ``np.frombuffer`` per chunk (see ``Reader.to_arrays``), and a message encodes with one
``struct.pack`` (or ``ndarray.tobytes``).

JSON channels (low-rate data)
-----------------------------
``encoding="jsonschema"``, message encoding ``json``: compact UTF-8 JSON objects; non-finite floats become
``null`` (JSON has no NaN, and Foxglove parses with ``JSON.parse``), numpy scalars/arrays become numbers and
lists. Times that Foxglove should show as times are ``{"sec", "nsec"}`` objects; exact nanosecond integers
are kept too (``t_ns``), though JavaScript reads integers above 2**53 approximately.
"""

from __future__ import annotations

import base64
import json
import math
import re
import struct
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

CDR_LE_HEADER = b"\x00\x01\x00\x00"
SCHEMA_ENCODING_OMGIDL = "omgidl"
SCHEMA_ENCODING_JSONSCHEMA = "jsonschema"
MESSAGE_ENCODING_CDR = "cdr"
MESSAGE_ENCODING_JSON = "json"
DEFAULT_MODULE = "hil"


class SchemaError(ValueError):
    """A channel's field specification or schema text is not one this package writes or reads."""


# type code -> (IDL spelling, numpy dtype, size = CDR alignment, struct code)
PRIMITIVES: dict[str, tuple[str, str, int, str]] = {
    "f8": ("double", "<f8", 8, "d"),
    "f4": ("float", "<f4", 4, "f"),
    "i1": ("int8", "i1", 1, "b"),
    "u1": ("uint8", "u1", 1, "B"),
    "i2": ("int16", "<i2", 2, "h"),
    "u2": ("uint16", "<u2", 2, "H"),
    "i4": ("int32", "<i4", 4, "i"),
    "u4": ("uint32", "<u4", 4, "I"),
    "i8": ("int64", "<i8", 8, "q"),
    "u8": ("uint64", "<u8", 8, "Q"),
    "bool": ("boolean", "?", 1, "?"),
}
# IDL spellings -> type code (both the IDL 4 names we write and the classic ones)
_IDL_TO_CODE = {v[0]: k for k, v in PRIMITIVES.items()}
_IDL_TO_CODE.update({
    "long long": "i8", "unsigned long long": "u8", "long": "i4", "unsigned long": "u4",
    "short": "i2", "unsigned short": "u2", "octet": "u1", "bool": "bool",
})
_ALIASES = {"float64": "f8", "double": "f8", "float32": "f4", "int8": "i1", "uint8": "u1", "int16": "i2",
            "uint16": "u2", "int32": "i4", "uint32": "u4", "int64": "i8", "uint64": "u8", "boolean": "bool",
            "?": "bool", "b1": "bool"}

# Words an IDL member or type name may not be (IDL 4.2 keywords and the extra ones Foxglove's grammar
# treats as keywords). IDL identifiers also collide case-insensitively.
IDL_KEYWORDS = frozenset(w.lower() for w in """
abstract any alias attribute bitfield bitmask bitset boolean case char component connector const consumes
context custom default double exception emits enum eventtype factory FALSE finder fixed float getraises
getter home import in inout interface local long manages map mirrorport module multiple native Object
octet oneway out primarykey private port porttype provides public publishes raises readonly setraises
setter sequence short string struct supports switch TRUE truncatable typedef typeid typename typeprefix
unsigned union uses ValueBase valuetype void wchar wstring int8 uint8 int16 int32 int64 uint16 uint32
uint64 byte
""".split())

_IDENT = re.compile(r"[A-Za-z][A-Za-z0-9_]*\Z")
_ARRAY_SPEC = re.compile(r"\s*([A-Za-z0-9?]+)\s*(?:\[\s*(\d+)\s*\])?\s*\Z")


def _check_identifier(name: str, what: str) -> None:
    if not isinstance(name, str) or not _IDENT.match(name):
        raise SchemaError(f"{what} {name!r} is not an IDL identifier (a letter, then letters, digits or '_')")
    if name.lower() in IDL_KEYWORDS:
        raise SchemaError(f"{what} {name!r} is an IDL keyword")


@dataclass(frozen=True)
class Field:
    name: str
    code: str          # key of PRIMITIVES
    count: int         # 1 for a scalar, N for a fixed array
    is_array: bool
    offset: int        # byte offset in the CDR body (after the 4-byte header)

    @property
    def idl_type(self) -> str:
        return PRIMITIVES[self.code][0]

    @property
    def size(self) -> int:
        return PRIMITIVES[self.code][2]


def parse_field_spec(spec: Any) -> tuple[str, int, bool]:
    """'f8' | 'f8[66]' | ('f8', 66) | numpy dtype-like -> (code, count, is_array)."""
    if isinstance(spec, tuple) and len(spec) == 2:
        code, count = spec
        code = _normal_code(code)
        if not isinstance(count, (int, np.integer)) or int(count) < 1:
            raise SchemaError(f"array length must be a positive int, got {count!r}")
        return code, int(count), True
    if isinstance(spec, str):
        m = _ARRAY_SPEC.match(spec)
        if not m:
            raise SchemaError(f"bad field type {spec!r}: use e.g. 'f8', 'i4', 'u4', 'bool' or 'f8[66]'")
        code = _normal_code(m.group(1))
        if m.group(2) is None:
            return code, 1, False
        n = int(m.group(2))
        if n < 1:
            raise SchemaError(f"array length must be positive in {spec!r}")
        return code, n, True
    if isinstance(spec, (type, np.dtype)):
        return _normal_code(np.dtype(spec).str.lstrip("<>|=")), 1, False
    raise SchemaError(f"bad field type {spec!r}")


def _normal_code(code: Any) -> str:
    c = str(code).strip().lower()
    c = _ALIASES.get(c, c)
    if c not in PRIMITIVES:
        raise SchemaError(f"unknown field type {code!r}; allowed: {', '.join(PRIMITIVES)} (optionally [N])")
    return c


def _align(offset: int, size: int) -> int:
    return (offset + size - 1) // size * size


class PackedLayout:
    """A flat CDR struct: field offsets, the IDL text, a numpy dtype, and the encoder/decoders."""

    def __init__(self, struct_name: str, fields: Mapping[str, Any] | Sequence[tuple[str, Any]],
                 module: str = DEFAULT_MODULE):
        _check_identifier(struct_name, "struct name")
        if module:
            for part in module.split("::"):
                _check_identifier(part, "module name")
        items = list(fields.items()) if isinstance(fields, Mapping) else list(fields)
        if not items:
            raise SchemaError("a packed channel needs at least one field")
        seen: dict[str, str] = {}
        out: list[Field] = []
        offset = 0
        for name, spec in items:
            _check_identifier(name, "field name")
            low = name.lower()
            if low in seen:
                raise SchemaError(f"field {name!r} collides with {seen[low]!r} (IDL names are case-insensitive)")
            if low == struct_name.lower():
                raise SchemaError(f"field {name!r} may not have the struct's name")
            seen[low] = name
            code, count, is_array = parse_field_spec(spec)
            size = PRIMITIVES[code][2]
            offset = _align(offset, size)
            out.append(Field(name, code, count, is_array, offset))
            offset += size * count
        self.module = module
        self.struct_name = struct_name
        self.fields: tuple[Field, ...] = tuple(out)
        self.body_size = offset
        self.message_size = len(CDR_LE_HEADER) + offset
        self.names = tuple(f.name for f in out)
        self.n_scalars = sum(f.count for f in out)
        self.dtype = np.dtype({
            "names": [f.name for f in out],
            "formats": [(PRIMITIVES[f.code][1], (f.count,)) if f.is_array else PRIMITIVES[f.code][1] for f in out],
            "offsets": [f.offset for f in out],
            "itemsize": self.body_size,
        })
        # struct format for a flat sequence of scalars, pad bytes where CDR aligns
        fmt, pos = ["<"], 0
        for f in out:
            if f.offset > pos:
                fmt.append(f"{f.offset - pos}x")
            fmt.append(f"{f.count}{PRIMITIVES[f.code][3]}" if f.count > 1 else PRIMITIVES[f.code][3])
            pos = f.offset + f.size * f.count
        self.struct = struct.Struct("".join(fmt))
        assert self.struct.size == self.body_size
        codes = {f.code for f in out}
        # one primitive type and no padding: a flat array of that type *is* the body
        self.homogeneous = len(codes) == 1
        self.scalar_dtype = np.dtype(PRIMITIVES[next(iter(codes))][1]) if self.homogeneous else None
        self._slot_codes = [f.code for f in out for _ in range(f.count)]
        # float64 fields, then only bool ones (no padding between): a float array's bytes and its flags' bytes
        n_f8 = next((i for i, c in enumerate(self._slot_codes) if c != "f8"), len(self._slot_codes))
        tail = set(self._slot_codes[n_f8:])
        self._f8_then_bool = n_f8 if n_f8 and tail == {"bool"} and PRIMITIVES["bool"][3] == "?" else None

    # ---- schema -------------------------------------------------------------------------------
    @property
    def schema_name(self) -> str:
        return f"{self.module}::{self.struct_name}" if self.module else self.struct_name

    @property
    def idl(self) -> str:
        lines = [f"// flat CDR struct (XCDR1, little-endian encapsulation 00 01 00 00), {self.body_size} bytes after",
                 "// the header; written by dh-hil-bench recordings"]
        indent = ""
        modules = self.module.split("::") if self.module else []
        for m in modules:
            lines.append(f"{indent}module {m} {{")
            indent += "  "
        lines.append(f"{indent}struct {self.struct_name} {{")
        for f in self.fields:
            arr = f"[{f.count}]" if f.is_array else ""
            lines.append(f"{indent}  {f.idl_type} {f.name}{arr};")
        lines.append(f"{indent}}};")
        for _ in modules:
            indent = indent[:-2]
            lines.append(f"{indent}}};")
        return "\n".join(lines) + "\n"

    def field_list(self) -> list[tuple[str, str]]:
        """[(name, 'f8' | 'f8[66]' ...)], the spec this layout was built from."""
        return [(f.name, f"{f.code}[{f.count}]" if f.is_array else f.code) for f in self.fields]

    def __eq__(self, other) -> bool:
        return (isinstance(other, PackedLayout) and self.schema_name == other.schema_name
                and self.fields == other.fields)

    def __hash__(self):
        return hash((self.schema_name, self.fields))

    def __repr__(self) -> str:
        return f"PackedLayout({self.schema_name}, {len(self.fields)} fields, {self.body_size} B)"

    # ---- encoding -----------------------------------------------------------------------------
    def new_record(self) -> np.ndarray:
        """A zeroed 0-d structured array of this layout: fill ``rec['name'] = ...`` and write it."""
        return np.zeros((), dtype=self.dtype)

    def encode(self, values: Any) -> bytes:
        """CDR message bytes (header included) from:

        * a structured numpy array/record of ``self.dtype`` (fastest for mixed layouts),
        * a flat sequence / 1-d array of all scalars in field order (arrays expanded in place),
        * a sequence with one entry per field (arrays as sequences), or
        * a dict name -> value (every field required).
        """
        if type(values) is list or type(values) is tuple:        # the common case first (no ABC checks)
            if len(values) == self.n_scalars:
                return self._pack_flat(values)
        elif isinstance(values, np.ndarray):
            nf = self._f8_then_bool
            if nf is not None and values.dtype == np.float64 and values.shape == (self.n_scalars,):
                # what struct packs: each float's bytes, 1 for a true flag (any non-zero value, NaN too)
                return CDR_LE_HEADER + values[:nf].tobytes() + (values[nf:] != 0.0).tobytes()
            if values.dtype.names is not None:
                if values.dtype != self.dtype:
                    raise ValueError(f"{self.schema_name}: record dtype differs from the channel's layout")
                if values.size != 1:
                    raise ValueError(f"{self.schema_name}: one record per message, got {values.size}")
                return CDR_LE_HEADER + values.tobytes()
            if values.size == self.n_scalars:
                if self.homogeneous and (values.dtype == self.scalar_dtype
                                         or values.dtype.kind == self.scalar_dtype.kind == "f"):
                    return CDR_LE_HEADER + values.astype(self.scalar_dtype, copy=False).tobytes()
                return self._pack_flat(values.ravel().tolist())
        elif isinstance(values, np.void) and values.dtype == self.dtype:
            return CDR_LE_HEADER + values.tobytes()
        elif isinstance(values, Mapping):
            return self._pack_mapping(values)
        if not isinstance(values, (Sequence, np.ndarray)) or isinstance(values, (str, bytes)):
            raise TypeError(f"{self.schema_name}: values must be a sequence, array or dict, got {type(values).__name__}")
        n = len(values)
        if n == self.n_scalars:
            return self._pack_flat(values)
        if n == len(self.fields):
            return self._pack_mapping(dict(zip(self.names, values)))
        raise ValueError(f"{self.schema_name}: expected {self.n_scalars} scalar values in field order "
                         f"(or {len(self.fields)} per-field values), got {n}")

    def _pack_flat(self, values: Sequence) -> bytes:
        try:
            return CDR_LE_HEADER + self.struct.pack(*values)
        except struct.error:
            pass
        conv = [_convert(v, c, self, i) for i, (v, c) in enumerate(zip(values, self._slot_codes))]
        try:
            return CDR_LE_HEADER + self.struct.pack(*conv)
        except struct.error as e:
            raise ValueError(f"{self.schema_name}: {e}") from None

    def _pack_mapping(self, values: Mapping) -> bytes:
        missing = [n for n in self.names if n not in values]
        extra = [k for k in values if k not in self.dtype.names]
        if missing or extra:
            raise ValueError(f"{self.schema_name}: missing fields {missing}, unknown fields {extra}")
        rec = np.zeros((), dtype=self.dtype)
        for f in self.fields:
            v = values[f.name]
            if f.is_array:
                a = np.asarray(v)
                if a.shape != (f.count,):
                    raise ValueError(f"{self.schema_name}.{f.name}: expected {f.count} values, got shape {a.shape}")
                _check_range(a, f, self)
                rec[f.name] = a
            else:
                _check_range(np.asarray(v), f, self)
                rec[f.name] = v
        return CDR_LE_HEADER + rec.tobytes()

    # ---- decoding -----------------------------------------------------------------------------
    def check_message(self, data: bytes) -> None:
        if len(data) < self.message_size:
            raise SchemaError(f"{self.schema_name}: message of {len(data)} bytes, layout needs {self.message_size}")
        if data[:4] != CDR_LE_HEADER:
            raise SchemaError(f"{self.schema_name}: encapsulation {data[:4].hex()} is not CDR_LE 00010000")

    def decode(self, data: bytes) -> dict[str, Any]:
        """One message -> {field: numpy scalar | 1-d array (a copy)}."""
        self.check_message(data)
        rec = np.frombuffer(data, dtype=self.dtype, count=1, offset=4)[0]
        return {f.name: (rec[f.name].copy() if f.is_array else rec[f.name]) for f in self.fields}

    def decode_flat(self, data: bytes) -> tuple:
        """One message -> flat tuple of Python scalars in field order (the inverse of a flat ``encode``)."""
        self.check_message(data)
        return self.struct.unpack_from(data, 4)

    def decode_bodies(self, bodies: bytes, count: int) -> np.ndarray:
        """``count`` bodies (without headers) back to back -> structured array."""
        return np.frombuffer(bodies, dtype=self.dtype, count=count)

    @classmethod
    def from_idl(cls, text: str, schema_name: str | None = None) -> "PackedLayout":
        return parse_idl(text, schema_name)


def _convert(v: Any, code: str, layout: PackedLayout, slot: int):
    if code == "bool":
        return bool(v)
    if code[0] in "iu":
        iv = int(v)
        if iv != v:
            raise ValueError(f"{layout.schema_name}: value {v!r} at position {slot} is not an integer ({code})")
        return iv
    return float(v)


def _check_range(a: np.ndarray, f: Field, layout: PackedLayout) -> None:
    if f.code[0] in "iu" and a.size:
        if a.dtype.kind == "f":
            if not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
                raise ValueError(f"{layout.schema_name}.{f.name}: non-integer value for {f.code}")
        info = np.iinfo(np.dtype(PRIMITIVES[f.code][1]))
        if a.dtype.kind in "iuf" and (np.min(a) < info.min or np.max(a) > info.max):
            raise ValueError(f"{layout.schema_name}.{f.name}: value out of range for {f.code}")


# ---- a reader for the IDL subset this package writes -------------------------------------------
_IDL_COMMENT = re.compile(r"//[^\n]*|/\*.*?\*/", re.S)
_IDL_TOKEN = re.compile(r"\s*(::|[{};\[\]]|[A-Za-z_][A-Za-z0-9_]*|\d+)")


def parse_idl(text: str, schema_name: str | None = None) -> PackedLayout:
    """Parse ``module M { struct S { T name; T name[N]; ... }; };`` (modules nest; ``schema_name``
    'M::S' picks the root type) back into a :class:`PackedLayout`. Anything else (sequences, strings,
    nested structs, typedefs, annotations) is a :class:`SchemaError`: not a packed channel of this package."""
    try:
        return _parse_idl(text, schema_name)
    except IndexError:
        raise SchemaError("IDL: unexpected end of schema text") from None


def _parse_idl(text: str, schema_name: str | None = None) -> PackedLayout:
    src = _IDL_COMMENT.sub(" ", text)
    toks: list[str] = []
    pos = 0
    while pos < len(src):
        m = _IDL_TOKEN.match(src, pos)
        if not m:
            if src[pos:].strip() == "":
                break
            raise SchemaError(f"unsupported IDL near {src[pos:pos + 30]!r}")
        toks.append(m.group(1))
        pos = m.end()
    structs: dict[str, list[tuple[str, Any]]] = {}
    i = 0
    scope: list[str] = []

    def expect(tok: str):
        nonlocal i
        if i >= len(toks) or toks[i] != tok:
            raise SchemaError(f"IDL: expected {tok!r}, found {toks[i] if i < len(toks) else 'end'!r}")
        i += 1

    while i < len(toks):
        t = toks[i]
        if t == "module":
            scope.append(toks[i + 1])
            i += 2
            expect("{")
        elif t == "}":
            i += 1
            expect(";")
            if not scope:
                raise SchemaError("IDL: unbalanced '}'")
            scope.pop()
        elif t == "struct":
            name = toks[i + 1]
            i += 2
            expect("{")
            members: list[tuple[str, Any]] = []
            while toks[i] != "}":
                words = []
                while toks[i] not in (";", "[") and not (words and _is_member_name(toks, i)):
                    words.append(toks[i])
                    i += 1
                mname = toks[i]
                i += 1
                idl_type = " ".join(words)
                if idl_type not in _IDL_TO_CODE:
                    raise SchemaError(f"IDL: member type {idl_type!r} is not a primitive this package reads")
                code = _IDL_TO_CODE[idl_type]
                if toks[i] == "[":
                    n = int(toks[i + 1])
                    i += 2
                    expect("]")
                    members.append((mname, (code, n)))
                else:
                    members.append((mname, code))
                expect(";")
            i += 1
            expect(";")
            structs["::".join(scope + [name])] = members
        else:
            raise SchemaError(f"IDL: unsupported token {t!r}")
    if scope:
        raise SchemaError("IDL: unclosed module")
    if not structs:
        raise SchemaError("IDL: no struct")
    if schema_name is None:
        if len(structs) != 1:
            raise SchemaError("IDL: several structs and no root type name")
        schema_name = next(iter(structs))
    if schema_name not in structs:
        raise SchemaError(f"IDL: root type {schema_name!r} not defined (have {list(structs)})")
    *mods, sname = schema_name.split("::")
    return PackedLayout(sname, structs[schema_name], module="::".join(mods))


def _is_member_name(toks: list[str], i: int) -> bool:
    # the member name is the word right before ';' or '['
    return i + 1 < len(toks) and toks[i + 1] in (";", "[")


# ---- JSON ----------------------------------------------------------------------------------------
def time_object(t_ns: int) -> dict[str, int]:
    """Foxglove's time convention: {"sec": s, "nsec": ns} with 0 <= nsec < 1e9."""
    s, ns = divmod(int(t_ns), 1_000_000_000)
    return {"sec": s, "nsec": ns}


TIME_SCHEMA = {"type": "object", "title": "time",
               "properties": {"sec": {"type": "integer", "minimum": 0},
                              "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
               "required": ["sec", "nsec"]}


def json_object_schema(title: str, properties: Mapping[str, Any] | None = None, required: Iterable[str] = (),
                       description: str | None = None, additional: bool = True) -> dict:
    """A jsonschema for an object channel; ``properties`` values may be short type names
    ('number', 'integer', 'string', 'boolean', 'time', 'array', 'object') or full schema dicts."""
    props = {}
    for k, v in (properties or {}).items():
        if isinstance(v, str):
            v = dict(TIME_SCHEMA) if v == "time" else {"type": v}
        props[k] = v
    schema = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "type": "object",
              "properties": props, "additionalProperties": additional}
    req = list(required)
    if req:
        schema["required"] = req
    if description:
        schema["description"] = description
    return schema


def check_json_schema(schema: Any) -> dict:
    """Structural checks Foxglove needs: an object schema, JSON-serialisable, no ``$ref``."""
    if not isinstance(schema, Mapping):
        raise SchemaError("json_schema must be a dict")
    if schema.get("type") != "object":
        raise SchemaError('a JSON channel schema must have "type": "object" (Foxglove requires it)')
    text = json.dumps(schema)
    if '"$ref"' in text:
        raise SchemaError("Foxglove does not support $ref in JSON schemas")
    return dict(schema)


def _json_default(o: Any):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(o)).decode("ascii")
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    raise TypeError(f"cannot record a {type(o).__name__} in JSON")


def _sanitize(o: Any):
    """Replace non-finite floats by None (deep copy of containers)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, Mapping):
        return {k: _sanitize(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_sanitize(v) for v in o]
    if isinstance(o, np.ndarray):
        return _sanitize(o.tolist())
    if isinstance(o, np.floating):
        return _sanitize(float(o))
    return o


def json_encode(obj: Mapping) -> bytes:
    """Compact UTF-8 JSON; NaN/inf -> null; numpy -> plain numbers; bytes -> base64 strings."""
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_json_default,
                          ensure_ascii=False).encode("utf-8")
    except ValueError:
        return json.dumps(_sanitize(obj), separators=(",", ":"), allow_nan=False, default=_json_default,
                          ensure_ascii=False).encode("utf-8")


def json_decode(data: bytes) -> Any:
    return json.loads(data)


# ---- Foxglove's well-known schemas -------------------------------------------------------------------------
#: foxglove.Log, the JSON schema Foxglove publishes (foxglove-sdk schemas/jsonschema/Log.json, the fields of
#: docs.foxglove.dev/docs/visualization/message-schemas/log): the Log panel lists a channel of this schema name
FOXGLOVE_LOG = "foxglove.Log"
FOXGLOVE_LOG_SCHEMA = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "title": "time",
                      "properties": {"sec": {"type": "integer", "minimum": 0},
                                     "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
                      "description": "Timestamp of log message"},
        "level": {"title": "foxglove.LogLevel", "description": "Log level",
                  "oneOf": [{"title": "UNKNOWN", "const": 0, "description": "Unknown log level"},
                            {"title": "DEBUG", "const": 1, "description": "Debug log level"},
                            {"title": "INFO", "const": 2, "description": "Info log level"},
                            {"title": "WARNING", "const": 3, "description": "Warning log level"},
                            {"title": "ERROR", "const": 4, "description": "Error log level"},
                            {"title": "FATAL", "const": 5, "description": "Fatal log level"}]},
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
}
#: foxglove.LogLevel
LOG_UNKNOWN, LOG_DEBUG, LOG_INFO, LOG_WARNING, LOG_ERROR, LOG_FATAL = range(6)


def foxglove_log(t_ns: int, level: int, message: str, name: str) -> dict:
    """One foxglove.Log message (``file`` empty and ``line`` 0: a bench event has no source line)."""
    if level not in range(6):
        raise ValueError(f"foxglove.Log level must be 0..5 (UNKNOWN..FATAL), got {level!r}")
    return {"timestamp": time_object(t_ns), "level": level, "message": str(message), "name": str(name),
            "file": "", "line": 0}
