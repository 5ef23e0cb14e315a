"""serve.limits' GIL-friendly JSON: a batch's body decoded element by element and its answer
encoded in chunks give exactly what json.loads and Starlette's JSONResponse give."""

from __future__ import annotations

import json
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from starlette.responses import JSONResponse

from cabbie.serve.limits import encode_json, loads_in_pieces

scalars = st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text()
values = st.recursive(
    scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=4)
    ),
    max_leaves=12,
)
documents = st.dictionaries(
    st.sampled_from(["pairs", "depart", "method", "x", "pairs "]), values, max_size=4
) | st.builds(lambda p, rest: {**rest, "pairs": p}, st.lists(values, max_size=8),
              st.dictionaries(st.text(max_size=4), values, max_size=3))  # fmt: skip


def _same_as_json_loads(text: str) -> None:
    try:
        want: Any = json.loads(text)
    except ValueError:
        with pytest.raises(ValueError):
            loads_in_pieces(text, "pairs")
        return
    assert loads_in_pieces(text, "pairs") == want


@settings(max_examples=300, deadline=None)
@given(documents, st.sampled_from([None, 0, 2]), st.sampled_from([(",", ":"), (", ", ": ")]))
def test_a_body_decoded_in_pieces_is_what_json_loads_decodes(
    doc: dict[str, Any], indent: int | None, seps: tuple[str, str]
) -> None:
    _same_as_json_loads(json.dumps(doc, indent=indent, separators=seps))


@settings(max_examples=300, deadline=None)
@given(documents, st.data())
def test_a_damaged_body_is_refused_as_json_loads_refuses_it(doc: dict[str, Any], data: Any) -> None:
    text = json.dumps(doc)
    i = data.draw(st.integers(0, len(text)))
    damage = data.draw(st.sampled_from(["cut", "drop", ",", "}", "]", "[", '"', " x", ":"]))
    if damage == "cut":
        bad = text[:i]
    elif damage == "drop":
        bad = text[:i] + text[i + 1 :]
    else:
        bad = text[:i] + damage + text[i:]
    _same_as_json_loads(bad)


@pytest.mark.parametrize(
    "text",
    ['{"pairs": [1, 2,]}', '{"pairs": [1 2]}', '{"a": 1,}', '{,}', '{"pairs": []} x', " {} ",
     '{"pairs": [] , "pairs": 3}', '[1, 2]', '{"pairs": [{"a": NaN}]}', "", "{"],
)  # fmt: skip
def test_edge_cases_decode_or_fail_as_json_loads(text: str) -> None:
    _same_as_json_loads(text)


@settings(max_examples=200, deadline=None)
@given(
    st.dictionaries(st.text(max_size=4).filter(lambda k: k != "routes"), values, max_size=3),
    st.lists(values, max_size=20),
    st.integers(1, 5),
)
def test_an_answer_encoded_in_chunks_is_the_bytes_jsonresponse_sends(
    head: dict[str, Any], routes: list[Any], chunk: int
) -> None:
    try:
        want = JSONResponse({**head, "routes": routes}).body
    except ValueError:  # inf or NaN: JSON has none
        with pytest.raises(ValueError, match="not JSON compliant"):
            encode_json(head, "routes", iter(routes), chunk)
        return
    assert encode_json(head, "routes", iter(routes), chunk) == want


def test_encoding_in_chunks_refuses_a_head_with_the_list_in_it() -> None:
    with pytest.raises(ValueError, match="in the answer's head"):
        encode_json({"routes": [], "count": 0}, "routes", [])
