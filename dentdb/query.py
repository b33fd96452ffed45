"""The catalog filter language: a small grammar of our own, parsed and evaluated without ``eval``.

A database is shared between researchers, so a filter is data, never code: the text is tokenised
and parsed here into a tree of comparisons, every field name is checked against the schema and
every value against the field's type and vocabulary, and the tree is evaluated with vectorised
numpy operations over the catalog columns (pandas is not needed to filter).

Grammar (keywords are case-insensitive)::

    filter     := [or_expr]
    or_expr    := and_expr ("or" and_expr)*
    and_expr   := not_expr ("and" not_expr)*
    not_expr   := "not" not_expr | "(" or_expr ")" | comparison
    comparison := operand (CMP operand)+          # chains: 18 <= age <= 30
                | NAME ["not"] "in" "[" [literal ("," literal)* [","]] "]"
                | NAME                            # a boolean field, e.g. enhanced
    CMP        := "==" | "!=" | "<" | "<=" | ">" | ">="
    operand    := NAME | literal
    literal    := NUMBER | STRING ('...' or "...", backslash escapes) | true | false | null

Semantics

* Every comparison is between one field and one value (either side). A chain ``a <= x <= b`` is
  ``a <= x and x <= b``.
* Number fields (age, n_teeth, voxel_mm) take all six comparisons; text and vocabulary fields
  (gender, race, repair, jaw, specimen_kind, subject, ...) take ``==``, ``!=`` and ``in``; values of
  a vocabulary field must belong to its vocabulary (case-sensitive).
* List fields (``tooth_types``, also spelled ``tooth_type``): ``tooth_type == "mandibular_molar"``
  means the list *contains* it, ``!=`` means it does not, ``tooth_type in [a, b]`` means it contains
  at least one of them.
* A missing value (unknown age, no gender) satisfies no comparison, not even ``!=``;
  ``not (...)`` is plain negation, so ``not gender == "F"`` includes records of unknown gender.
  ``field == null`` / ``field != null`` select records where the value is missing / known.
* An empty filter selects every record.

Example: ``gender == "F" and 18 <= age <= 30 and repair == "pre" and tooth_type == "mandibular_molar"``.
"""
from __future__ import annotations

import difflib
import re
from collections.abc import Hashable, Mapping
from dataclasses import dataclass

import numpy as np

from .errors import FilterError

__all__ = ["FilterError", "Field", "Filter", "compile_filter", "schema_fields", "as_field", "is_missing"]

MAX_FILTER_LENGTH = 10_000
MAX_NESTING = 64


# ----------------------------------------------------------------------------------------------
# Fields
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Field:
    """A filterable catalog column.

    Attributes
    ----------
    name : str
        Column name in the catalog table.
    kind : str
        "number", "integer", "string" or "boolean" (of the items, for a list field).
    vocabulary : tuple of str or None
        Allowed values of a controlled-vocabulary field.
    is_list : bool
        True when each record holds a list (e.g. tooth_types).
    """

    name: str
    kind: str
    vocabulary: tuple[str, ...] | None = None
    is_list: bool = False

    @property
    def numeric(self) -> bool:
        return self.kind in ("number", "integer")


_KINDS = ("number", "integer", "string", "boolean")


def as_field(name: str, spec) -> Field:
    """Build a Field from a Field, a kind name, a vocabulary list or a resolved JSON Schema fragment."""
    if isinstance(spec, Field):
        return spec
    if isinstance(spec, str):
        if spec not in _KINDS:
            raise FilterError(f"field '{name}': unknown kind {spec!r} (one of {', '.join(_KINDS)})")
        return Field(name, spec)
    if isinstance(spec, (list, tuple)):
        return Field(name, "string", tuple(str(v) for v in spec))
    if isinstance(spec, Mapping):
        is_list = spec.get("type") == "array"
        item = spec.get("items", {}) if is_list else spec
        kind = item.get("type", "string")
        if isinstance(kind, list):  # e.g. ["number", "null"]
            kind = next((k for k in kind if k != "null"), "string")
        vocabulary = tuple(item["enum"]) if "enum" in item else None
        if vocabulary is not None and kind not in _KINDS:
            kind = "string"
        return Field(name, kind if kind in _KINDS else "string", vocabulary, is_list)
    raise FilterError(f"field '{name}': cannot describe a field with {type(spec).__name__}")


def schema_fields(schema: str = "subject", extra: Mapping | None = None) -> dict[str, Field]:
    """The filterable fields of ``schemas/<schema>.json`` (plus ``extra`` name -> spec)."""
    from dentdb.metadata import schema_properties  # metadata owns the schema resolution

    fields = {name: as_field(name, prop) for name, prop in schema_properties(schema).items()}
    fields.update({name: as_field(name, spec) for name, spec in (extra or {}).items()})
    return fields


# ----------------------------------------------------------------------------------------------
# Tokens
# ----------------------------------------------------------------------------------------------

_TOKEN_RE = re.compile(r"""
    (?P<space>\s+)
  | (?P<number>-?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)(?![A-Za-z_])
  | (?P<string>"(?:[^"\\]|\\.)*"|'(?:[^'\\]|\\.)*')
  | (?P<name>[A-Za-z_][A-Za-z0-9_]*)
  | (?P<op>==|!=|<=|>=|<|>)
  | (?P<punct>[()\[\],])
""", re.VERBOSE)
_KEYWORDS = ("and", "or", "not", "in", "true", "false", "null")
_ESCAPE_RE = re.compile(r"\\(.)")


@dataclass(frozen=True)
class _Token:
    kind: str  # number string name keyword op punct end
    text: str
    pos: int
    value: object = None


def _tokenize(text: str) -> list[_Token]:
    tokens, pos = [], 0
    while pos < len(text):
        match = _TOKEN_RE.match(text, pos)
        if match is None:
            char = text[pos]
            if char in "\"'":
                raise _syntax(pos, f"unterminated string starting with {char}")
            if char == "=":
                raise _syntax(pos, "use '==' to compare")
            if text.startswith(("&&", "||"), pos) or char == "!":
                raise _syntax(pos, "use 'and', 'or', 'not'")
            raise _syntax(pos, f"unexpected character {char!r}")
        kind, piece = match.lastgroup, match.group()
        if kind == "number":
            tokens.append(_Token(kind, piece, pos, float(piece)))
        elif kind == "string":
            tokens.append(_Token(kind, piece, pos, _ESCAPE_RE.sub(r"\1", piece[1:-1])))
        elif kind == "name" and piece.lower() in _KEYWORDS:
            tokens.append(_Token("keyword", piece.lower(), pos))
        elif kind != "space":
            tokens.append(_Token(kind, piece, pos))
        pos = match.end()
    tokens.append(_Token("end", "end of filter", len(text)))
    return tokens


def _syntax(pos: int, message: str) -> FilterError:
    return FilterError(f"filter syntax error at character {pos + 1}: {message}", pos)


# ----------------------------------------------------------------------------------------------
# Parser -> tree of tuples:
#   ("all",)  ("and", [nodes])  ("or", [nodes])  ("not", node)
#   ("cmp", Field, op, value)   value None = null      ("in", Field, values, negate)
# ----------------------------------------------------------------------------------------------

_FLIP = {"<": ">", "<=": ">=", ">": "<", ">=": "<=", "==": "==", "!=": "!="}


@dataclass(frozen=True)
class _Name:
    text: str
    pos: int


@dataclass(frozen=True)
class _Literal:
    value: object  # float, str, bool or None (null)
    pos: int
    text: str


class _Parser:
    def __init__(self, text: str, fields: dict[str, Field]):
        self.tokens = _tokenize(text)
        self.fields = fields
        self.i = 0
        self.depth = 0

    # -- token helpers
    @property
    def tok(self) -> _Token:
        return self.tokens[self.i]

    def take(self) -> _Token:
        tok = self.tokens[self.i]
        self.i += 1
        return tok

    def at(self, kind: str, text: str | None = None) -> bool:
        return self.tok.kind == kind and (text is None or self.tok.text == text)

    def expect(self, kind: str, text: str, what: str) -> _Token:
        if not self.at(kind, text):
            raise _syntax(self.tok.pos, f"expected {what}, got {self._shown(self.tok)}")
        return self.take()

    @staticmethod
    def _shown(tok: _Token) -> str:
        return tok.text if tok.kind == "end" else repr(tok.text)

    # -- grammar
    def parse(self) -> tuple:
        if self.at("end"):
            return ("all",)
        node = self.or_expr()
        if not self.at("end"):
            raise _syntax(self.tok.pos, f"expected 'and', 'or' or the end, got {self._shown(self.tok)}")
        return node

    def or_expr(self) -> tuple:
        parts = [self.and_expr()]
        while self.at("keyword", "or"):
            self.take()
            parts.append(self.and_expr())
        return parts[0] if len(parts) == 1 else ("or", parts)

    def and_expr(self) -> tuple:
        parts = [self.not_expr()]
        while self.at("keyword", "and"):
            self.take()
            parts.append(self.not_expr())
        return parts[0] if len(parts) == 1 else ("and", parts)

    def not_expr(self) -> tuple:
        self.depth += 1
        if self.depth > MAX_NESTING:
            raise _syntax(self.tok.pos, f"nested more than {MAX_NESTING} levels deep")
        try:
            if self.at("keyword", "not"):
                self.take()
                return ("not", self.not_expr())
            if self.at("punct", "("):
                self.take()
                node = self.or_expr()
                self.expect("punct", ")", "')'")
                return node
            return self.comparison()
        finally:
            self.depth -= 1

    def operand(self) -> _Name | _Literal:
        tok = self.take()
        if tok.kind == "name":
            return _Name(tok.text, tok.pos)
        if tok.kind in ("number", "string"):
            return _Literal(tok.value, tok.pos, tok.text)
        if tok.kind == "keyword" and tok.text in ("true", "false", "null"):
            return _Literal({"true": True, "false": False, "null": None}[tok.text], tok.pos, tok.text)
        raise _syntax(tok.pos, f"expected a field or a value, got {self._shown(tok)}")

    def comparison(self) -> tuple:
        first = self.operand()
        if self.at("keyword", "in") or (self.at("keyword", "not")
                                        and self.tokens[self.i + 1].kind == "keyword"
                                        and self.tokens[self.i + 1].text == "in"):
            negate = self.take().text == "not"
            if negate:
                self.take()
            return self.membership(first, negate)
        if not self.at("op"):
            if isinstance(first, _Name):
                field = self.field(first)
                if field.kind == "boolean" and not field.is_list:
                    return ("cmp", field, "==", True)
                raise _syntax(self.tok.pos, f"expected a comparison (==, !=, <, ...) after "
                                            f"'{first.text}', got {self._shown(self.tok)}")
            raise _syntax(first.pos, f"a value alone is not a condition: {first.text}")
        operands, ops = [first], []
        while self.at("op"):
            ops.append(self.take())
            operands.append(self.operand())
        conditions = [self.pair(operands[k], ops[k], operands[k + 1]) for k in range(len(ops))]
        return conditions[0] if len(conditions) == 1 else ("and", conditions)

    def membership(self, name, negate: bool) -> tuple:
        if not isinstance(name, _Name):
            raise _syntax(name.pos, "'in' needs a field on its left, e.g. race in [\"white\", \"asian\"]")
        field = self.field(name)
        self.expect("punct", "[", "'[' to start the list of values")
        values = []
        while not self.at("punct", "]"):
            item = self.operand()
            if not isinstance(item, _Literal) or item.value is None:
                raise _syntax(item.pos, f"a list after 'in' holds values, got {item.text}")
            values.append(self.check_value(field, "==", item))
            if not self.at("punct", ","):
                break
            self.take()
        self.expect("punct", "]", "',' or ']' in the list of values")
        return ("in", field, tuple(values), negate)

    def pair(self, left, op_tok: _Token, right) -> tuple:
        op = op_tok.text
        if isinstance(left, _Literal) and isinstance(right, _Literal):
            raise _syntax(left.pos, f"a comparison needs a field: {left.text} {op} {right.text}")
        if isinstance(left, _Name) and isinstance(right, _Name):
            known = [n for n in (left, right) if self.lookup(n.text) is not None]
            if len(known) == 2:
                raise _syntax(left.pos, f"compare a field with a value, not two fields "
                                        f"({left.text} {op} {right.text})")
            if len(known) == 1:
                field, other = self.lookup(known[0].text), (right if known[0] is left else left)
                if field.vocabulary or field.kind == "string":
                    raise FilterError(
                        f"filter: text values need quotes: {field.name} {op} \"{other.text}\"", other.pos)
            raise self.unknown(left if self.lookup(left.text) is None else right)
        if isinstance(left, _Literal):  # 30 > age  ->  age < 30
            left, right, op = right, left, _FLIP[op]
        field = self.field(left)
        return ("cmp", field, op, self.check_value(field, op, right))

    # -- names and values
    def lookup(self, name: str) -> Field | None:
        if name in self.fields:
            return self.fields[name]
        for alias in (name + "s", name[:-1] if name.endswith("s") else None):
            if alias in self.fields and self.fields[alias].is_list:
                return self.fields[alias]  # tooth_type <-> tooth_types
        return None

    def unknown(self, name: _Name) -> FilterError:
        close = difflib.get_close_matches(name.text, list(self.fields), n=1, cutoff=0.6)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        return FilterError(f"filter: unknown field '{name.text}'{hint}; fields: "
                           f"{', '.join(sorted(self.fields))}", name.pos)

    def field(self, name: _Name) -> Field:
        field = self.lookup(name.text)
        if field is None:
            raise self.unknown(name)
        return field

    def check_value(self, field: Field, op: str, lit: _Literal):
        """The literal's value converted for ``field``, or a FilterError saying why it cannot be."""
        value = lit.value
        if value is None:
            if op not in ("==", "!="):
                raise FilterError(f"filter: null only works with == and != ({field.name} {op} null)",
                                  lit.pos)
            return None
        if field.is_list and field.numeric:
            raise FilterError(f"filter: '{field.name}' holds a list of numbers and cannot be "
                              f"compared (filter on a scalar field such as voxel_mm)", lit.pos)
        if op not in ("==", "!=") and not field.numeric:
            what = "a list field" if field.is_list else f"a {field.kind} field"
            raise FilterError(f"filter: '{field.name}' is {what}; use ==, != or in (not {op})", lit.pos)
        if field.numeric:
            if isinstance(value, bool) or not isinstance(value, float):
                raise FilterError(f"filter: '{field.name}' is a number; got {lit.text}", lit.pos)
            return value
        if field.kind == "boolean":
            if not isinstance(value, bool):
                raise FilterError(f"filter: '{field.name}' is true or false; got {lit.text}", lit.pos)
            return value
        if not isinstance(value, str):
            raise FilterError(f"filter: '{field.name}' is text; put the value in quotes "
                              f"(got {lit.text})", lit.pos)
        if field.vocabulary is not None and value not in field.vocabulary:
            close = [v for v in field.vocabulary if v.lower() == value.lower()] or \
                difflib.get_close_matches(value, field.vocabulary, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise FilterError(f"filter: {value!r} is not a valid {field.name} value{hint}; one of "
                              f"{', '.join(repr(v) for v in field.vocabulary)}", lit.pos)
        return value


# ----------------------------------------------------------------------------------------------
# Evaluation
# ----------------------------------------------------------------------------------------------

def is_missing(value) -> bool:
    """A missing catalog cell: None, NaN, or pandas' NA / NaT in a user's DataFrame."""
    if value is None:
        return True
    if isinstance(value, (float, np.floating)):
        return bool(np.isnan(value))
    return type(value).__name__ in ("NAType", "NaTType")


def _cells(column, n: int) -> np.ndarray:
    """A table column as a 1-D numpy array (object dtype for text and lists)."""
    if hasattr(column, "to_numpy"):  # a pandas Series: positions, whatever its index
        column = column.to_numpy()
    if isinstance(column, np.ndarray) and column.ndim == 1:
        return column
    cells = np.empty(n, dtype=object)  # filled one by one: a list is one cell, not a row of cells
    for index, value in enumerate(column):
        cells[index] = value
    return cells


def _hits(cells: np.ndarray, values: tuple) -> np.ndarray:
    """Per cell: is it one of ``values``? (Unhashable cells, e.g. lists, never are.)"""
    wanted = set(values)
    if cells.dtype != object:
        return np.isin(cells, list(wanted))
    out = np.zeros(len(cells), dtype=bool)
    for index, value in enumerate(cells):
        try:
            out[index] = value in wanted
        except TypeError:
            pass
    return out


class _Columns:
    """Catalog columns converted once per ``mask`` call (a field used twice is converted once).

    Plain numpy: the command line filters a catalogue without importing pandas.
    """

    def __init__(self, table):
        self.table = table
        if isinstance(table, np.ndarray) and table.dtype.names:
            self.n, self.names = len(table), set(table.dtype.names)
        elif isinstance(table, Mapping):  # a dict of columns or a dentdb CatalogTable
            self.names = set(table)
            self.n = len(next(iter(table.values()))) if table else 0
        elif hasattr(table, "columns") and hasattr(table, "__len__"):  # a DataFrame
            self.n, self.names = len(table), set(table.columns)
        else:
            raise FilterError(f"filter: cannot filter a {type(table).__name__}; "
                              "give a DataFrame, a structured array or a dict of columns")
        self.cache = {}

    def values(self, name: str) -> np.ndarray:
        """The column's cells (all None when the table lacks it)."""
        key = ("val", name)
        if key not in self.cache:
            self.cache[key] = (np.full(self.n, None, dtype=object) if name not in self.names
                               else _cells(self.table[name], self.n))
        return self.cache[key]

    def missing(self, name: str) -> np.ndarray:
        key = ("missing", name)
        if key not in self.cache:
            cells = self.values(name)
            self.cache[key] = (np.isnan(cells) if cells.dtype.kind in "fc" else
                               np.zeros(self.n, bool) if cells.dtype != object else
                               np.fromiter(map(is_missing, cells), bool, self.n))
        return self.cache[key]

    def numbers(self, name: str) -> np.ndarray:
        """The column as floats, NaN where missing or not a number."""
        key = ("num", name)
        if key not in self.cache:
            cells = self.values(name)
            if cells.dtype.kind in "biuf":
                numbers = cells.astype(float)
            else:
                numbers = np.full(self.n, np.nan)
                for index, value in enumerate(cells):
                    if isinstance(value, (int, float, np.number, str)) and not is_missing(value):
                        try:
                            numbers[index] = float(value)
                        except ValueError:
                            pass
            self.cache[key] = numbers
        return self.cache[key]

    def contains_any(self, name: str, values: tuple) -> np.ndarray:
        """Per row of a list column: does its list hold one of ``values``? (False where missing.)"""
        missing, wanted, memo = self.missing(name), set(values), {}
        hit = np.zeros(self.n, dtype=bool)
        for index, value in enumerate(self.values(name)):
            if missing[index]:
                continue
            try:  # catalogue lists repeat (tuples of tooth types): each distinct one is read once
                hit[index] = memo[value]
            except KeyError:
                hit[index] = memo[value] = _listed(value, wanted)
            except TypeError:  # an unhashable cell (a list in a user's table)
                hit[index] = _listed(value, wanted)
        return hit


def _listed(value, wanted: set) -> bool:
    listed = (value.split(";") if isinstance(value, str)  # "a;b" as CSV files write lists
              else value if isinstance(value, (list, tuple, np.ndarray)) else (value,))
    return any(isinstance(item, Hashable) and item in wanted for item in listed)


def _evaluate(node: tuple, cols: _Columns) -> np.ndarray:
    kind = node[0]
    if kind == "all":
        return np.ones(cols.n, dtype=bool)
    if kind == "and":
        return np.logical_and.reduce([_evaluate(n, cols) for n in node[1]])
    if kind == "or":
        return np.logical_or.reduce([_evaluate(n, cols) for n in node[1]])
    if kind == "not":
        return ~_evaluate(node[1], cols)
    if kind == "cmp":
        _, field, op, value = node
        if value is None:
            missing = cols.missing(field.name)
            return missing if op == "==" else ~missing
        if field.is_list:
            return _contains(cols, field, (value,), negate=(op == "!="))
        if field.numeric:
            x = cols.numbers(field.name)
            with np.errstate(invalid="ignore"):
                result = {"==": np.equal, "!=": np.not_equal, "<": np.less, "<=": np.less_equal,
                          ">": np.greater, ">=": np.greater_equal}[op](x, value)
            return result & ~np.isnan(x) if op == "!=" else result
        return _isin(cols, field, (value,), negate=(op == "!="))
    if kind == "in":
        _, field, values, negate = node
        if field.is_list:
            return _contains(cols, field, values, negate)
        if field.numeric:
            x = cols.numbers(field.name)
            hit = np.isin(x, np.asarray(values, dtype=float))
            return (~hit & ~np.isnan(x)) if negate else hit
        return _isin(cols, field, values, negate)
    raise AssertionError(f"unknown filter node {kind}")


def _isin(cols: _Columns, field: Field, values: tuple, negate: bool) -> np.ndarray:
    hit = _hits(cols.values(field.name), values)
    return (~hit & ~cols.missing(field.name)) if negate else hit


def _contains(cols: _Columns, field: Field, values: tuple, negate: bool) -> np.ndarray:
    hit = cols.contains_any(field.name, values)
    return (~hit & ~cols.missing(field.name)) if negate else hit


# ----------------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Filter:
    """A compiled filter.

    Attributes
    ----------
    text : str
        The filter as written.
    fields_used : tuple of str
        Catalog columns the filter reads.
    """

    text: str
    tree: tuple
    fields_used: tuple[str, ...]

    def mask(self, table) -> np.ndarray:
        """Boolean array, True for the rows of ``table`` the filter selects.

        Parameters
        ----------
        table : pandas.DataFrame, structured ndarray or dict of columns
            The catalog. A field the table has no column for counts as missing in every row.
            List columns hold lists/tuples/arrays or ';'-joined strings.
        """
        cols = _Columns(table)
        if cols.n == 0:
            return np.zeros(0, dtype=bool)
        return _evaluate(self.tree, cols)

    def select(self, table):
        """The rows of a DataFrame the filter selects."""
        return table[self.mask(table)]


def _used(node: tuple) -> list[str]:
    if node[0] in ("and", "or"):
        return [name for child in node[1] for name in _used(child)]
    if node[0] == "not":
        return _used(node[1])
    if node[0] in ("cmp", "in"):
        return [node[1].name]
    return []


def compile_filter(text: str | None, fields: Mapping | None = None) -> Filter:
    """Parse and check a filter against the catalog fields.

    Parameters
    ----------
    text : str or None
        Filter text (see the module docstring for the grammar); empty or None selects everything.
    fields : mapping, optional
        Field name -> Field, kind ("number", "integer", "string", "boolean"), vocabulary list, or
        JSON Schema fragment. Default: ``schema_fields()``, the fields of ``schemas/subject.json``.

    Returns
    -------
    Filter

    Raises
    ------
    FilterError
        Syntax error (with the character position), unknown field (with a suggestion), a value of
        the wrong type or outside the field's vocabulary.
    """
    text = "" if text is None else text
    if not isinstance(text, str):
        raise FilterError(f"filter: expected text, got {type(text).__name__}")
    if len(text) > MAX_FILTER_LENGTH:
        raise FilterError(f"filter: {len(text)} characters is longer than {MAX_FILTER_LENGTH}")
    resolved = schema_fields() if fields is None else {n: as_field(n, s) for n, s in fields.items()}
    tree = _Parser(text, resolved).parse()
    return Filter(text=text, tree=tree, fields_used=tuple(dict.fromkeys(_used(tree))))
