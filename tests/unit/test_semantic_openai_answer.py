"""The openai backend's answer: the schema, the 448×448 <-> frame coordinate
mapping, parsing and validation against the tree, the logprob confidence, and the
prompt file. Pure functions; no network."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from breathvl.errors import BackendUnavailable, InvalidPrompt
from breathvl.semantic.answer import (
    MODEL_IMAGE_SIZE,
    SCHEMA_NAME,
    Answer,
    ParsedAnswer,
    Rejection,
    answer_from_proposal_fields,
    answer_json_schema,
    branch_confidence,
    from_model_coords,
    parse_answer,
    to_model_coords,
)
from breathvl.semantic.context import MotionContext
from breathvl.semantic.prompts import context_sentence, load_prompt
from breathvl.semantic.proposal import ProposedLandmark

NAMES = frozenset({"Trachea", "RMB", "LMB"})


def answer(**fields: object) -> str:
    doc: dict[str, object] = {"landmarks": [{"name": "RMB", "x": 112.0, "y": 336.0}],
                              "branch": "Trachea", "insertion_depth": 0.4,
                              "description": "carina ahead"}
    doc.update(fields)
    return json.dumps(doc)


def test_schema_has_the_patients_names_as_enums_and_is_strict() -> None:
    s = answer_json_schema(["Trachea", "RMB", "LMB", "RMB"])
    assert s["properties"]["branch"]["enum"] == ["Trachea", "RMB", "LMB"]  # deduplicated
    item = s["properties"]["landmarks"]["items"]
    assert item["properties"]["name"]["enum"] == ["Trachea", "RMB", "LMB"]
    # OpenAI strict mode: every property required, no extra properties, at every level
    for obj in (s, item):
        assert obj["additionalProperties"] is False
        assert set(obj["required"]) == set(obj["properties"])
    assert set(s["properties"]) == set(Answer.model_fields)
    assert "$ref" not in json.dumps(s)
    with pytest.raises(ValueError):
        answer_json_schema([])
    assert SCHEMA_NAME.replace("_", "").isalnum()


def test_coordinates_scale_each_axis_with_the_corner_origin() -> None:
    # a 200 x 100 frame: x scales by 448/200 = 2.24, y by 448/100 = 4.48
    assert to_model_coords(0.0, 0.0, 200, 100) == (0.0, 0.0)
    assert to_model_coords(200.0, 100.0, 200, 100) == (448.0, 448.0)
    assert to_model_coords(50.0, 25.0, 200, 100) == pytest.approx((112.0, 112.0))
    assert from_model_coords(112.0, 112.0, 200, 100) == pytest.approx((50.0, 25.0))
    x, y = from_model_coords(*to_model_coords(13.7, 91.2, 200, 100), 200, 100)
    assert (x, y) == pytest.approx((13.7, 91.2))
    with pytest.raises(ValueError):
        to_model_coords(1.0, 1.0, 0, 100)


def test_answer_from_proposal_fields_maps_landmarks_into_the_model_image() -> None:
    a = answer_from_proposal_fields(
        "RMB", 0.123456, [ProposedLandmark("LMB", 100.0, 50.0), ("RMB", 10.0, 190.0)],
        "view", 200, 200)
    assert a.branch == "RMB" and a.insertion_depth == 0.123
    assert [(lm.name, lm.x, lm.y) for lm in a.landmarks] == [("LMB", 224.0, 112.0),
                                                             ("RMB", 22.4, 425.6)]
    assert json.loads(a.model_dump_json())["landmarks"][0] == {"name": "LMB", "x": 224.0,
                                                               "y": 112.0}


def test_a_valid_answer_maps_landmarks_back_to_frame_pixels() -> None:
    p = parse_answer(answer(), NAMES, 200, 100)
    assert isinstance(p, ParsedAnswer)
    assert p.branch == "Trachea" and p.insertion_depth == 0.4 and not p.depth_clamped
    # (112, 336) in 448 px -> (112 * 200/448, 336 * 100/448) = (50, 75)
    assert p.landmarks == (ProposedLandmark("RMB", 50.0, 75.0),)
    assert p.description == "carina ahead"


@pytest.mark.parametrize(("content", "reason"), [
    (None, "empty_answer"), ("  ", "empty_answer"),
    ('{"branch": "RMB", "insertion_depth": 0.2', "malformed_json"),  # cut short
    ('{"branch": "RMB", "insertion_depth": NaN, "landmarks": [], "description": ""}',
     "malformed_json"),
    ("[1, 2]", "off_schema"),
    ('{"branch": "RMB"}', "off_schema"),
    (answer(insertion_depth="deep"), "off_schema"),
    (answer(extra_field=1), "off_schema"),
    (answer(landmarks=[{"name": "RMB", "x": 1.0}]), "off_schema"),
    (answer(insertion_depth=0.5).replace("0.5", "1e999"), "off_schema"),  # read as inf
    (answer(branch="RB11"), "unknown_branch"),
])
def test_bad_answers_are_rejected_with_their_reason(content: str | None, reason: str) -> None:
    p = parse_answer(content, NAMES, 200, 200)
    assert isinstance(p, Rejection) and p.reason == reason, p


@pytest.mark.parametrize(("depth", "clamped"), [(1.7, 1.0), (-0.2, 0.0)])
def test_a_depth_outside_the_unit_interval_is_clamped_and_flagged(depth: float,
                                                                 clamped: float) -> None:
    p = parse_answer(answer(insertion_depth=depth), NAMES, 200, 200)
    assert isinstance(p, ParsedAnswer)
    assert p.insertion_depth == clamped and p.raw_depth == depth and p.depth_clamped
    assert f"insertion_depth {depth:g} was outside [0, 1]" in p.description


def test_unknown_and_off_image_landmarks_are_dropped_and_counted() -> None:
    lms = [{"name": "RMB", "x": 10.0, "y": 10.0}, {"name": "RB99", "x": 5.0, "y": 5.0},
           {"name": "LMB", "x": 460.0, "y": 10.0}, {"name": "LMB", "x": 448.0, "y": 0.0}]
    p = parse_answer(answer(landmarks=lms), NAMES, 448, 448)
    assert isinstance(p, ParsedAnswer)
    assert [lm.name for lm in p.landmarks] == ["RMB", "LMB"]  # 448 is on the edge: kept
    assert p.dropped == {"unknown_name": 1, "outside_image": 1}
    assert "dropped 1 landmarks with unknown names and 1 outside the image" in p.description


def _tokens(content: str, cuts: list[int], logprobs: list[float]) -> dict[str, object]:
    bounds = [0, *cuts, len(content)]
    pieces = [content[a:b] for a, b in zip(bounds, bounds[1:], strict=False)]
    assert len(pieces) == len(logprobs)
    return {"content": [{"token": t, "logprob": lp, "top_logprobs": []}
                        for t, lp in zip(pieces, logprobs, strict=True)]}


def test_confidence_is_the_probability_of_the_branch_tokens() -> None:
    content = '{"branch": "RMB", "insertion_depth": 0.5}'
    start = content.index("RMB")
    # tokens: prefix | "R" | "MB" | rest -> only the two branch tokens count
    lp = _tokens(content, [start, start + 1, start + 3], [-0.01, -0.2, -0.1, -3.0])
    assert branch_confidence(content, lp) == pytest.approx(math.exp(-0.3))
    # a token straddling the value's start counts too
    lp = _tokens(content, [start - 1, start + 3], [-0.01, -0.5, -3.0])
    assert branch_confidence(content, lp) == pytest.approx(math.exp(-0.5))


def test_confidence_is_unknown_without_usable_logprobs() -> None:
    content = '{"branch": "RMB"}'
    assert branch_confidence(content, None) is None
    assert branch_confidence(content, {"content": None}) is None
    # tokens that do not spell the content (another tokenizer's pieces)
    assert branch_confidence(content, {"content": [{"token": "x", "logprob": 0.0}]}) is None
    assert branch_confidence('{"x": 1}', _tokens('{"x": 1}', [], [-0.1])) is None


def test_the_packaged_prompt_renders_the_three_tasks_and_the_context() -> None:
    prompt = load_prompt()
    assert prompt.version == "brea-vl-v1" and prompt.schema_name == SCHEMA_NAME
    ctx = MotionContext(("Trachea", "RMB", "RIB"))
    text = prompt.user_text(ctx, ["Trachea", "RMB", "RIB"])
    assert ctx.text() in text and "Trachea, RMB, RIB" in text
    for task in ("Landmarks", "Branch", "Insertion depth"):
        assert task in text
    assert f"{MODEL_IMAGE_SIZE}x{MODEL_IMAGE_SIZE}" in text and "$" not in text
    assert MotionContext().text() in prompt.user_text(None, ["Trachea"])
    msgs = prompt.messages("data:image/jpeg;base64,AAAA", ctx, ["Trachea"])
    assert [m["role"] for m in msgs] == ["system", "user"]
    assert [p["type"] for p in msgs[1]["content"]] == ["image_url", "text"]
    assert context_sentence(None).endswith("unknown.")
    assert context_sentence(ctx) == "The scope has passed Trachea → RMB → RIB."


def test_a_bad_prompt_file_is_refused_with_what_is_wrong(tmp_path: Path) -> None:
    f = tmp_path / "p.json"
    base = {"version": "x1", "answer_schema": {"name": "a", "version": 1}, "system": "",
            "user": "Context: ${motion_context}"}
    f.write_text(json.dumps(base))
    assert load_prompt(f).messages("u", None, ["T"])[0]["role"] == "user"  # no system
    for change, message in (({"user": "no context here"}, "motion_context"),
                            ({"user": "${motion_context} ${patient}"}, "unknown placeholders"),
                            ({"user": "${motion_context} costs $5"}, "stray"),
                            ({"answer_schema": {"name": "a", "version": 2}}, "version"),
                            ({"answer_schema": {"name": "a b", "version": 1}}, "name"),
                            ({"image_size": 336}, "image_size")):
        f.write_text(json.dumps({**base, **change}))
        with pytest.raises(InvalidPrompt, match=message):
            load_prompt(f)
    f.write_text("{not json")
    with pytest.raises(InvalidPrompt, match="not JSON"):
        load_prompt(f)
    with pytest.raises(BackendUnavailable, match="cannot read"):
        load_prompt(tmp_path / "missing.json")
