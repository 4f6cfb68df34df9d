"""A flatbuffers verifier for Python, driven by a table's field list.

flatbuffers' Python runtime has no verifier: its readers follow offsets
without bounds checks, so a damaged buffer makes them read garbage or raise
anywhere. ``check_buffer`` does, for a size-prefixed buffer whose root is a
flat table (scalars, enums, strings, vectors of scalars: no nested tables or
structs), what the C++ ``flatbuffers::Verifier`` does, and names the first
problem it finds:

  * the size: at most ``max_bytes``; at least the 12-byte header ([u32 size
    prefix][u32 root offset][4-byte file identifier]); exactly 4 + the size
    prefix (truncated / trailing bytes);
  * the file identifier;
  * the root table and its vtable inside the buffer and aligned, and the
    sizes they give inside the buffer;
  * each field present in the vtable inside its table and aligned to its
    width; for strings and vectors, the offset and the whole data inside the
    buffer, strings NUL-terminated; required fields present.

After it passes, the generated readers only touch bytes inside the buffer.
Contents (sizes that fit each other, enum values, UTF-8) are the caller's
to check.

Example::

    from gesture_jax.runtime import flatbuffer_check as fbc

    fields = (fbc.Field('seq', 'ulong'), fbc.Field('label', 'string', required=True))
    fbc.check_buffer(fbc.bytes_view(buf), b'GJGE', fields, max_bytes=4096)  # InvalidBuffer
"""

from __future__ import annotations

import struct
from typing import Mapping, NamedTuple

HEADER_BYTES = 12  # size prefix, root offset, file identifier

# The .fbs scalar types and their widths in bytes.
SCALAR_BYTES = {
    'bool': 1, 'byte': 1, 'ubyte': 1, 'short': 2, 'ushort': 2, 'int': 4, 'uint': 4, 'float': 4,
    'long': 8, 'ulong': 8, 'double': 8
}

_U16 = struct.Struct('<H')
_U32 = struct.Struct('<I')
_I32 = struct.Struct('<i')


class Field(NamedTuple):
  """A table field, in slot order: its .fbs name and type."""
  name: str
  type: str  # a scalar, an enum name, 'string', or a vector of scalars like '[float]'
  required: bool = False


class InvalidBuffer(ValueError):
  """A buffer that fails a check; the message names the check."""


def bytes_view(buf) -> memoryview:
  """``buf`` as a flat byte memoryview; TypeError if it is not bytes-like."""
  try:
    view = memoryview(buf)
  except TypeError:
    raise TypeError(f'a message must be bytes-like, got {type(buf).__name__}') from None
  if view.ndim != 1 or view.itemsize != 1:
    view = view.cast('B')
  return view


def check_buffer(view: memoryview, identifier: bytes, fields: tuple[Field, ...], max_bytes: int,
                 enums: Mapping[str, str] | None = None,
                 known: Mapping[bytes, str] | None = None) -> None:
  """Verifies a size-prefixed buffer whose root table has ``fields``.

  Args:
    view: the buffer, from ``bytes_view``.
    identifier: the expected 4-byte file identifier.
    fields: the root table's fields in slot order.
    max_bytes: the largest acceptable buffer.
    enums: enum type name -> its underlying scalar type.
    known: other identifiers -> what they are, to name them in the error.

  Raises:
    InvalidBuffer: naming the first failed check.
  """
  enums, known = enums or {}, known or {}
  n = len(view)
  if n > max_bytes:
    raise InvalidBuffer(f'oversized: {n} bytes, more than max_bytes = {max_bytes}')
  if n < HEADER_BYTES:
    raise InvalidBuffer(f'truncated: {n} bytes, shorter than the {HEADER_BYTES}-byte header')
  size = _U32.unpack_from(view, 0)[0] + 4
  if size > n:
    raise InvalidBuffer(f'truncated: {n} bytes, its size prefix says {size}')
  if size < n:
    raise InvalidBuffer(f'{n - size} trailing bytes after the {size} its size prefix says')
  found = bytes(view[8:12])
  if found != identifier:
    raise InvalidBuffer(f'wrong schema: file identifier {found!r} '
                        f'({known.get(found, "none of ours")}), expected {identifier!r}')
  table = 4 + _U32.unpack_from(view, 4)[0]
  if table < HEADER_BYTES or table % 4 or table + 4 > n:
    raise InvalidBuffer(f'root table offset {table} lies outside the buffer or is misaligned')
  vtable = table - _I32.unpack_from(view, table)[0]
  if vtable < HEADER_BYTES or vtable % 2 or vtable + 4 > n:
    raise InvalidBuffer(f'vtable offset {vtable} lies outside the buffer or is misaligned')
  vtable_bytes = _U16.unpack_from(view, vtable)[0]
  table_bytes = _U16.unpack_from(view, vtable + 2)[0]
  if vtable_bytes < 4 or vtable_bytes % 2 or vtable + vtable_bytes > n:
    raise InvalidBuffer(f'vtable size {vtable_bytes} is invalid or runs past the buffer')
  if table_bytes < 4 or table + table_bytes > n:
    raise InvalidBuffer(f'table size {table_bytes} is invalid or runs past the buffer')
  for slot, field in enumerate(fields):
    entry = 4 + 2 * slot
    offset = _U16.unpack_from(view, vtable + entry)[0] if entry + 2 <= vtable_bytes else 0
    if offset == 0:
      if field.required:
        raise InvalidBuffer(f'the required field {field.name} is missing')
      continue
    _check_field(view, field, table + offset, offset, table_bytes, enums)


def _check_field(view: memoryview, field: Field, position: int, offset: int, table_bytes: int,
                 enums: Mapping[str, str]) -> None:
  """One present field at ``position``: inside its table, aligned, its data inside the buffer."""
  scalar = enums.get(field.type, field.type)
  width = SCALAR_BYTES.get(scalar, 4)  # strings and vectors: a 4-byte offset
  if offset < 4 or offset + width > table_bytes:
    raise InvalidBuffer(f'field {field.name} lies outside its table')
  if position % width:
    raise InvalidBuffer(f'field {field.name} is misaligned')
  if scalar in SCALAR_BYTES:
    return
  target = position + _U32.unpack_from(view, position)[0]
  if target % 4 or target + 4 > len(view):
    raise InvalidBuffer(f'field {field.name}: its data offset lies outside the buffer or is '
                        'misaligned')
  length = _U32.unpack_from(view, target)[0]
  if field.type == 'string':
    end = target + 4 + length
    if end + 1 > len(view):
      raise InvalidBuffer(f'field {field.name}: a {length}-byte string runs past the buffer')
    if view[end] != 0:
      raise InvalidBuffer(f'field {field.name}: the string is not NUL-terminated')
  else:
    element = SCALAR_BYTES[field.type[1:-1]]
    if target + 4 + length * element > len(view):
      raise InvalidBuffer(f'field {field.name}: {length} elements run past the buffer')
