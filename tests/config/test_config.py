"""Tests of the declarative config framework servofunnel.config.schema."""

from __future__ import annotations

import copy
import math
import pickle
import tomllib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servofunnel.config.schema import (
    REQUIRED,
    ConfigError,
    Field,
    ListOf,
    Section,
    Variant,
    apply_overrides,
    describe,
    dump_toml,
    load_config,
    load_toml,
    validate,
)
from servofunnel.errors import UserError

FUNNEL = Variant(
    "type",
    {
        "funnel_exponential": Section(
            {
                "s": Field(float, 5.0, ge=0, doc="psi = s exp(-q t) + c"),
                "q": Field(float, 0.1, ge=0),
                "c": Field(float, REQUIRED, gt=0, doc="final radius"),
            },
            doc="exponentially shrinking funnel",
        ),
        "constant": Section({"c": Field(float, 1.0, gt=0)}),
    },
    default="funnel_exponential",
    doc="funnel radius",
)

SCHEMA = Section(
    {
        "name": Field(str, "run", doc="a | pipe"),
        "rate": Field(float, 1000.0, gt=0, le=1e6, doc="Hz"),
        "seed": Field(int, 0, ge=0),
        "notes": Field(str, None),
        "controller": Section(
            {
                "feedback": Field(bool, True),
                "feedforward": Field(bool, True),
                "funnel": FUNNEL,
            }
        ),
        "bench": Section(
            {
                "sensor": Section(
                    {
                        "kind": Field(str, "encoder", choices=("encoder", "ideal")),
                        "cpr": Field(int, 4096, ge=1),
                    }
                ),
                "x0": Field(ListOf(float, 2, 2), [0, 0], ge=-10, lt=10),
                "tags": Field(ListOf(str, max_len=3), [], choices=("a", "b")),
            }
        ),
        "limits": Section({"u_max": Field(float, 1.0, gt=0, le=10)}, optional=True),
        "model": Variant(
            "kind",
            {"rigid": Section({"I": Field(float, 1.0, gt=0)}), "flex": Section({})},
            optional=True,
        ),
    },
    doc="test schema",
)

MINIMAL = {"controller": {"funnel": {"c": 0.5}}}


def err(data, schema=SCHEMA) -> str:
    with pytest.raises(ConfigError) as info:
        validate(schema, data)
    text = str(info.value)
    assert "\n" not in text
    return text


def with_c(extra: dict) -> dict:
    out = copy.deepcopy(MINIMAL)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k].update(v)
        else:
            out[k] = v
    return out


# -- validation: resolved values ----------------------------------------------------------


def test_validate_fills_defaults_converts_and_orders_keys():
    data = {"controller": {"funnel": {"c": 1}}, "rate": 2000, "bench": {"x0": [1, 2.5]}}
    original = copy.deepcopy(data)
    r = validate(SCHEMA, data)
    assert data == original  # input untouched
    assert list(r) == list(SCHEMA.fields)
    assert r["rate"] == 2000.0 and type(r["rate"]) is float
    assert r["controller"]["funnel"] == {"type": "funnel_exponential", "s": 5.0, "q": 0.1, "c": 1.0}
    assert type(r["controller"]["funnel"]["c"]) is float
    assert r["bench"]["x0"] == [1.0, 2.5] and all(type(x) is float for x in r["bench"]["x0"])
    assert r["bench"]["sensor"] == {"kind": "encoder", "cpr": 4096}
    assert r["notes"] is None and r["limits"] is None and r["model"] is None
    assert validate(SCHEMA, r) == r  # idempotent


def test_defaults_are_converted_and_not_shared_between_results():
    assert SCHEMA.fields["bench"].fields["x0"].default == [0.0, 0.0]
    r1 = validate(SCHEMA, MINIMAL)
    r1["bench"]["x0"].append(3.0)
    assert validate(SCHEMA, MINIMAL)["bench"]["x0"] == [0.0, 0.0]


def test_optional_sections_and_variants_when_given():
    r = validate(SCHEMA, with_c({"limits": {}, "model": {"kind": "rigid", "I": 2}}))
    assert r["limits"] == {"u_max": 1.0}
    assert r["model"] == {"kind": "rigid", "I": 2.0}
    r2 = validate(SCHEMA, with_c({"controller": {"funnel": {"type": "constant"}}}))
    assert r2["controller"]["funnel"] == {"type": "constant", "c": 1.0}


def test_non_finite_numbers_only_where_allowed():
    assert err({"rate": math.nan}) == "rate: must be finite, got nan"
    assert err({"rate": math.inf}) == "rate: must be finite, got inf"
    s = Section({"x": Field(float, finite=False)})
    assert validate(s, {"x": math.inf}) == {"x": math.inf}


# -- validation: every error kind ---------------------------------------------------------


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"controller": {"funnel": {"c": -1}}}, "controller.funnel.c: must be > 0, got -1.0"),
        (with_c({"bench": {"sensor": {"kind": "foo"}}}),
         "bench.sensor.kind: must be one of 'encoder', 'ideal', got 'foo'"),
        (with_c({"rate": "fast"}), "rate: expected a number, got 'fast'"),
        (with_c({"rate": True}), "rate: expected a number, got true"),
        (with_c({"rate": [1]}), "rate: expected a number, got a list of length 1"),
        (with_c({"rate": 0}), "rate: must be in (0, 1000000], got 0.0"),
        (with_c({"rate": 2e6}), "rate: must be in (0, 1000000], got 2000000.0"),
        (with_c({"seed": 1.5}), "seed: expected an integer, got 1.5"),
        (with_c({"seed": False}), "seed: expected an integer, got false"),
        (with_c({"seed": -1}), "seed: must be >= 0, got -1"),
        (with_c({"name": 3}), "name: expected a string, got 3"),
        (with_c({"controller": {"feedback": 1}}),
         "controller.feedback: expected true or false, got 1"),
        (with_c({"bench": 3}), "bench: expected a table, got 3"),
        (with_c({"bench": {"sensor": {"cpr": 0}}}), "bench.sensor.cpr: must be >= 1, got 0"),
        (with_c({"bench": {"x0": 1.0}}), "bench.x0: expected a list of 2 numbers, got 1.0"),
        (with_c({"bench": {"x0": [1, 2, 3]}}), "bench.x0: expected a list of 2 numbers, got 3"),
        (with_c({"bench": {"x0": [1, "a"]}}), "bench.x0[1]: expected a number, got 'a'"),
        (with_c({"bench": {"x0": [1, 10]}}), "bench.x0[1]: must be in [-10, 10), got 10.0"),
        (with_c({"bench": {"tags": ["a", "c"]}}),
         "bench.tags[1]: must be one of 'a', 'b', got 'c'"),
        (with_c({"bench": {"tags": ["a"] * 4}}),
         "bench.tags: expected a list of at most 3 strings, got 4"),
        (with_c({"limits": {"u_max": 11}}), "limits.u_max: must be in (0, 10], got 11.0"),
        ({}, "controller.funnel.c: required field missing: expected a number > 0"),
        ({"controller": {"funnel": {"type": "x"}}},
         "controller.funnel.type: must be one of 'funnel_exponential', 'constant', got 'x'"),
        ({"controller": {"funnel": {"type": 1}}},
         "controller.funnel.type: must be one of 'funnel_exponential', 'constant', got 1"),
        (with_c({"model": {"I": 1.0}}),
         "model.kind: required field missing: expected one of 'rigid', 'flex'"),
        (with_c({"model": {"kind": "flex", "I": 1.0}}), "model.I: unknown key (known: kind)"),
        ({"controller": {"funnel": {"type": "constant", "s": 1}}},
         "controller.funnel.s: unknown key (known: type, c)"),
        (with_c({"controller": {"fundel": {}}}),
         "controller.fundel: unknown key (known: feedback, feedforward, funnel); "
         "did you mean 'funnel'?"),
        (with_c({"zzz": 1}),
         "zzz: unknown key (known: name, rate, seed, notes, controller, bench, limits, model)"),
    ],
)
def test_error_messages_name_the_field_and_the_accepted_values(data, message):
    assert err(data) == message


def test_config_error_is_a_user_error_with_structured_fields_and_pickles():
    with pytest.raises(UserError) as info:
        validate(SCHEMA, {"controller": {"funnel": {"c": -1}}})
    e = info.value
    assert isinstance(e, ValueError)
    assert (e.path, e.message) == ("controller.funnel.c", "must be > 0, got -1.0")
    back = pickle.loads(pickle.dumps(e.with_file("x.toml")))
    assert str(back) == "x.toml: controller.funnel.c: must be > 0, got -1.0"
    located = ConfigError("", "bad\nthing", file="f.toml", line=3, column=2)
    assert str(located) == "f.toml:3:2: bad thing"


def test_validate_rejects_a_non_table_document_and_a_non_schema():
    assert err([1, 2]) == "expected a table, got a list of length 2"
    with pytest.raises(TypeError, match="schema: must be a Section or Variant"):
        validate(Field(float), {})


def test_a_variant_as_the_whole_schema():
    v = Variant("type", {"a": Section({"x": Field(int, 1)}), "b": Section({})})
    assert validate(v, {"type": "b"}) == {"type": "b"}
    assert validate(v, {"type": "a"}) == {"type": "a", "x": 1}
    assert err({}, v) == "type: required field missing: expected one of 'a', 'b'"


# -- schema definition errors -------------------------------------------------------------


@pytest.mark.parametrize(
    ("make", "exc", "match"),
    [
        (lambda: Field(float, -1.0, gt=0), ValueError, r"invalid default: default: must be > 0"),
        (lambda: Field(str, "x", ge=0), TypeError, "bounds only apply to numbers"),
        (lambda: Field(float, ge=0, gt=0), ValueError, "at most one of ge, gt"),
        (lambda: Field(float, le=0, lt=0), ValueError, "at most one of le, lt"),
        (lambda: Field(dict), TypeError, "Field.type: must be"),
        (lambda: Field(str, choices=()), ValueError, "choices: must not be empty"),
        (lambda: Field(str, choices=(1,)), ConfigError, "expected a string"),
        (lambda: Field(str, "c", choices=("a", "b")), ValueError, "must be one of 'a', 'b'"),
        (lambda: ListOf(float, 3, 2), ValueError, "min_len 3 > max_len 2"),
        (lambda: ListOf(dict), TypeError, "ListOf.item"),
        (lambda: ListOf(float, -1), ValueError, "ListOf.min_len"),
        (lambda: Section({"a": 1}), TypeError, "must be Field, Section or Variant"),
        (lambda: Variant("type", {}), ValueError, "options: must not be empty"),
        (lambda: Variant("type", {"a": Section({})}, default="b"), ValueError, "Variant.default"),
        (lambda: Variant("type", {"a": Section({"type": Field(str)})}), ValueError,
         "must not define the key 'type'"),
    ],
)
def test_inconsistent_schemas_are_rejected_when_defined(make, exc, match):
    with pytest.raises(exc, match=match):
        make()


# -- files --------------------------------------------------------------------------------


def test_load_toml_reports_file_line_and_column(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('rate = 1000\n[controller]\nfeedback = tru\n')
    with pytest.raises(ConfigError) as info:
        load_toml(p)
    e = info.value
    assert e.file == str(p) and e.line == 3 and e.column == 12
    assert str(e).startswith(f"{p}:3:12: invalid TOML: ")
    assert "\n" not in str(e)
    p.write_text('x = "unterminated')
    with pytest.raises(ConfigError, match=r":1:\d+: invalid TOML"):
        load_toml(p)
    with pytest.raises(ConfigError, match=r"missing\.toml: no such file"):
        load_toml(tmp_path / "missing.toml")
    p.write_bytes(b"x = '\xff'")
    with pytest.raises(ConfigError, match=r"not valid UTF-8 \(byte 5\)"):
        load_toml(p)
    p.write_text("[a]\nb = 1.5\n")
    assert load_toml(p) == {"a": {"b": 1.5}}


def test_load_config_applies_overrides_and_names_the_file(tmp_path):
    p = tmp_path / "exp.toml"
    p.write_text("[controller.funnel]\nc = 0.3\n")
    r = load_config(p, SCHEMA, ["rate=2000", "bench.sensor.kind=ideal"])
    assert r["rate"] == 2000.0 and r["bench"]["sensor"]["kind"] == "ideal"
    with pytest.raises(ConfigError, match=rf"^{p}: controller\.funnel\.c: must be > 0, got -2\.0$"):
        load_config(p, SCHEMA, ["controller.funnel.c=-2"])


# -- overrides ----------------------------------------------------------------------------


def test_overrides_parse_toml_literals_and_fall_back_to_bare_strings():
    data = {"rate": 5.0}
    out = apply_overrides(
        data,
        [
            "rate=2000",
            "seed = 3",
            "controller.feedback=false",
            "name=\"quoted # not a comment\"",
            "notes=a=b",
            "bench.sensor.kind=ideal",
            "bench.x0=[1, 2.5]",
            "limits={u_max = 2}",
            "controller.funnel.c=1e-3",
        ],
        SCHEMA,
    )
    assert data == {"rate": 5.0}  # not mutated
    assert out["rate"] == 2000 and out["seed"] == 3 and out["controller"]["feedback"] is False
    assert out["name"] == "quoted # not a comment" and out["notes"] == "a=b"
    assert out["bench"] == {"sensor": {"kind": "ideal"}, "x0": [1, 2.5]}
    assert out["limits"] == {"u_max": 2}
    r = validate(SCHEMA, out)
    assert r["controller"]["funnel"]["c"] == 1e-3 and r["limits"]["u_max"] == 2.0
    # a value that would smuggle in a second key stays a bare string
    assert apply_overrides({}, ["name=1\nseed = 2"], SCHEMA)["name"] == "1\nseed = 2"


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["controller.fundel.c=1"],
         "controller.fundel: unknown key (known: feedback, feedforward, funnel); "
         "did you mean 'funnel'?"),
        (["rate.x=1"], "rate: is a number, not a table"),
        (["bench.x0.y=1"], "bench.x0: is a list of 2 numbers, not a table"),
        (["abc"], "abc: override must have the form dotted.key=value"),
        (["=3"], "=3: override must have the form dotted.key=value"),
        (["a..b=3"], "a..b=3: override must have the form dotted.key=value"),
        (["controller.funnel.zz=1"], "controller.funnel.zz: unknown key (known: type, s, q, c)"),
        (["model.I=2"], "model.I: unknown until model.kind is set (one of 'rigid', 'flex')"),
        (["model.kind=soft", "model.I=2"],
         "model.kind: must be one of 'rigid', 'flex', got 'soft'"),
    ],
)
def test_override_paths_must_exist_in_the_schema(overrides, message):
    with pytest.raises(ConfigError) as info:
        apply_overrides({}, overrides, SCHEMA)
    assert str(info.value) == message


def test_overrides_follow_the_selected_variant():
    out = apply_overrides(MINIMAL, ["controller.funnel.type=constant", "controller.funnel.c=2"],
                          SCHEMA)
    assert validate(SCHEMA, out)["controller"]["funnel"] == {"type": "constant", "c": 2.0}
    with pytest.raises(ConfigError, match=r"controller\.funnel\.s: unknown key"):
        apply_overrides(out, ["controller.funnel.s=2"], SCHEMA)
    out2 = apply_overrides({}, ["model.kind=rigid", "model.I=3"], SCHEMA)
    assert out2 == {"model": {"kind": "rigid", "I": 3}}
    with pytest.raises(ConfigError, match="bench: expected a table, got 3"):
        apply_overrides({"bench": 3}, ["bench.x0=[1, 2]"], SCHEMA)


# -- dump_toml ----------------------------------------------------------------------------


def test_dump_toml_writes_valid_toml_for_awkward_values():
    data = {
        "s": 'quote " backslash \\ newline \n tab \t bell \x07 del \x7f unicode µ✓',
        "key with space": 1,
        "": 2,
        "f": [0.1, -0.0, 1e300, 5e-324, math.inf, -math.inf],
        "i": -(2**63),
        "b": [True, False],
        "arr": np.array([1.5, 2.0]),
        "tup": (1, "a"),
        "skip": None,
        "tables": [{"a": 1, "b": {"c": "x"}}, {}],
        "t": {"empty": {}, "x.y": {"z": 1, "n": None}},
    }
    text = dump_toml(data)
    back = tomllib.loads(text)
    assert back["s"] == data["s"]
    assert back["key with space"] == 1 and back[""] == 2
    assert back["f"] == data["f"] and math.copysign(1, back["f"][1]) == -1
    assert back["i"] == -(2**63) and back["b"] == [True, False]
    assert back["arr"] == [1.5, 2.0] and back["tup"] == [1, "a"]
    assert "skip" not in back
    assert back["tables"] == [{"a": 1, "b": {"c": "x"}}, {}]
    assert back["t"] == {"empty": {}, "x.y": {"z": 1}}
    assert math.isnan(tomllib.loads(dump_toml({"x": math.nan}))["x"])
    assert dump_toml({}) == ""


def test_dump_toml_rejects_what_toml_cannot_hold():
    with pytest.raises(TypeError, match=r"a\[1\]: TOML has no null"):
        dump_toml({"a": [1, None]})
    with pytest.raises(TypeError, match="x: cannot write a object as TOML"):
        dump_toml({"x": object()})
    with pytest.raises(TypeError, match="TOML keys must be strings"):
        dump_toml({1: 2})


# -- describe -----------------------------------------------------------------------------


def test_describe_renders_every_field_with_type_default_and_range():
    md = describe(SCHEMA, title="Experiment file")
    lines = md.splitlines()
    assert lines[0] == "## Experiment file" and "test schema" in lines
    assert "| field | type | default | range | description |" in lines
    assert "| `rate` | number | `1000.0` | in (0, 1000000] | Hz |" in lines
    assert "| `name` | string | `\"run\"` |  | a \\| pipe |" in lines
    assert "| `notes` | string | unset |  |  |" in lines
    assert "| `bench.x0` | list of 2 numbers | `[0.0, 0.0]` | each in [-10, 10) |  |" in lines
    assert any(
        ln.startswith("| `controller.funnel.c` | number | required | > 0 | (when "
                      "`controller.funnel.type = \"funnel_exponential\"`) final radius")
        for ln in lines
    )
    assert "| `limits` | table (optional) |  |  |  |" in lines
    assert any(ln.startswith("| `controller.funnel.type` | string | `\"funnel_exponential\"` | "
                             "one of 'funnel_exponential', 'constant' |") for ln in lines)
    # one row per leaf of the schema (+ section / option rows)
    # 4 top-level fields, controller 10, bench 6, limits 2, model 3
    assert sum(ln.startswith("| `") for ln in lines) == 25


# -- properties ---------------------------------------------------------------------------

_keys = st.text(max_size=6)
_scalars = st.one_of(
    st.integers(-(2**63), 2**63 - 1),
    st.floats(),
    st.text(max_size=10),
    st.booleans(),
)
_values = st.recursive(
    _scalars | st.lists(_scalars, max_size=4),
    lambda inner: st.dictionaries(_keys, inner, max_size=4) | st.lists(inner, max_size=3),
    max_leaves=20,
)
_documents = st.dictionaries(_keys, _values, max_size=6)


def same(a, b) -> bool:
    """Equality with NaN == NaN and type-exact numbers."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, list) and len(a) == len(b) and all(map(same, a, b))
    if isinstance(a, float):
        return isinstance(b, float) and (a == b or (math.isnan(a) and math.isnan(b)))
    return type(a) is type(b) and a == b


@settings(max_examples=200, deadline=None)
@given(_documents)
def test_dump_toml_round_trips_arbitrary_documents(doc):
    assert same(doc, tomllib.loads(dump_toml(doc)))


def _bounded_floats(f: Field):
    lo = f.ge if f.ge is not None else f.gt
    hi = f.le if f.le is not None else f.lt
    floats = st.floats(
        min_value=lo, max_value=hi, exclude_min=f.gt is not None, exclude_max=f.lt is not None,
        allow_nan=False, allow_infinity=False,
    )
    ints = st.integers(
        min_value=None if lo is None else math.floor(lo) + 1,
        max_value=None if hi is None else math.ceil(hi) - 1,
    )
    return floats | ints


def needs(node) -> bool:
    """Whether a document must contain ``node`` (it has a required field inside)."""
    if isinstance(node, Field):
        return node.default is REQUIRED
    if node.optional:
        return False
    if isinstance(node, Section):
        return any(needs(v) for v in node.fields.values())
    return node.default is None or needs(node.options[node.default])


def raw_data(node):
    """A strategy of raw (unresolved) documents that ``node`` accepts."""
    if isinstance(node, Field):
        if node.choices is not None:
            item = st.sampled_from(node.choices)
        else:
            base = node.type.item if isinstance(node.type, ListOf) else node.type
            item = {
                float: lambda: _bounded_floats(node),
                int: lambda: st.integers(
                    min_value=None if node.ge is None else math.ceil(node.ge),
                    max_value=None if node.le is None else math.floor(node.le),
                ),
                str: lambda: st.text(max_size=8),
                bool: st.booleans,
            }[base]()
        if isinstance(node.type, ListOf):
            return st.lists(item, min_size=node.type.min_len or 0, max_size=node.type.max_len or 4)
        return item
    if isinstance(node, Section):
        required = {k: raw_data(v) for k, v in node.fields.items() if needs(v)}
        optional = {k: raw_data(v) for k, v in node.fields.items() if k not in required}
        return st.fixed_dictionaries(required, optional=optional)
    return st.sampled_from(list(node.options)).flatmap(
        lambda name: raw_data(node.options[name]).map(lambda d: {node.key: name, **d})
    )


@settings(max_examples=150, deadline=None)
@given(raw_data(SCHEMA))
def test_resolved_configs_are_a_fixed_point_of_dump_load_validate(data):
    resolved = validate(SCHEMA, data)
    assert validate(SCHEMA, resolved) == resolved
    again = validate(SCHEMA, tomllib.loads(dump_toml(resolved)))
    assert same(resolved, again)


@settings(max_examples=200, deadline=None)
@given(
    lo=st.floats(-1e6, 1e6),
    width=st.floats(0, 1e6),
    x=st.floats(allow_nan=False, allow_infinity=False),
    closed=st.booleans(),
)
def test_bounds_accept_exactly_the_declared_interval(lo, width, x, closed):
    hi = lo + width
    kw = {"ge": lo, "le": hi} if closed else {"gt": lo, "lt": hi}
    schema = Section({"x": Field(float, **kw)})
    inside = lo <= x <= hi if closed else lo < x < hi
    if inside:
        assert validate(schema, {"x": x}) == {"x": x}
    else:
        with pytest.raises(ConfigError) as info:
            validate(schema, {"x": x})
        br = "[]" if closed else "()"
        lo_s = str(int(lo)) if lo.is_integer() else repr(lo)
        assert str(info.value).startswith(f"x: must be in {br[0]}{lo_s}, ")
        assert str(info.value).endswith(f"{br[1]}, got {x!r}")


@settings(max_examples=100, deadline=None)
@given(st.floats(min_value=0, exclude_min=True, allow_infinity=False))
def test_float_overrides_are_exact(c):
    out = apply_overrides(MINIMAL, [f"controller.funnel.c={c!r}"], SCHEMA)
    assert validate(SCHEMA, out)["controller"]["funnel"]["c"] == c


def test_importing_the_config_framework_does_not_import_the_simulator():
    import subprocess
    import sys

    code = (
        "import sys; import servofunnel.experiments as E; "
        "assert 'servofunnel.sim.simulator' not in sys.modules; "
        "assert 'load_experiment' in dir(E) and E.validate is not None; print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "ok"
