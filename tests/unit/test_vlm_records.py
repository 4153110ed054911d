"""The VLM's training samples: the compact answer (still the backend's answer, parsed
by the backend's own parser), the no-context prompt, reading export records, and the
plan's seeds (apart from every other set)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from breathvl.semantic.answer import Answer, AnswerLandmark, parse_answer
from breathvl.semantic.context import MotionContext
from breathvl.semantic.prompts import context_sentence, load_prompt
from breathvl.training.cases import CaseSpec
from breathvl.vlm.plan import (
    RESERVED_SEEDS,
    InvalidPlan,
    VlmPlan,
    check_plan,
    default_plan,
)
from breathvl.vlm.records import (
    CLEAR_VIEW,
    InvalidRecords,
    VqaSample,
    compact_answer,
    describe_degradations,
    read_export,
    without_context,
)

NAMES = ("Trachea", "RMB", "LMB", "RUL", "RIB", "LB1+2.a.1")


def test_compact_answer_orders_keys_rounds_and_describes_degradations() -> None:
    answer = Answer(landmarks=[AnswerLandmark(name="RUL", x=123.4, y=3.9),
                               AnswerLandmark(name="LB1+2.a.1", x=447.0, y=212.0)],
                    branch="RMB", insertion_depth=0.4249, description="long text")
    text = compact_answer(answer, ["motion_blur", "bubbles"])
    # 16-px steps: 123.4 -> 128, 3.9 -> 0, 447 -> 448, 212 -> 208; depth 0.4249 -> 0.4
    assert text == ('{"branch":"RMB","insertion_depth":0.4,"landmarks":['
                    '{"name":"RUL","x":128,"y":0},{"name":"LB1+2.a.1","x":448,"y":208}],'
                    '"description":"motion blur, bubbles"}')
    assert list(json.loads(text)) == ["branch", "insertion_depth", "landmarks", "description"]


def test_compact_answer_is_what_the_backend_parses() -> None:
    answer = Answer(landmarks=[AnswerLandmark(name="RIB", x=224.0, y=101.0)], branch="RMB",
                    insertion_depth=0.98, description="")
    parsed = parse_answer(compact_answer(answer, []), frozenset(NAMES), 200, 200)
    assert not hasattr(parsed, "reason"), parsed
    assert parsed.branch == "RMB"
    assert parsed.insertion_depth == 1.0  # 0.98 to the 0.1 step
    # 224 px of the 448-px image is 100 px of a 200-px frame; y 101 -> 96 -> 42.86
    assert [(lm.name, lm.x, round(lm.y, 2)) for lm in parsed.landmarks] == [("RIB", 100.0, 42.86)]
    assert parsed.description == CLEAR_VIEW


def test_compact_answer_clamps_depth_and_keeps_description_without_degradations() -> None:
    answer = Answer(branch="Trachea", insertion_depth=-0.2, description="as recorded")
    text = compact_answer(answer)
    assert json.loads(text) == {"branch": "Trachea", "insertion_depth": 0.0, "landmarks": [],
                                "description": "as recorded"}


def test_describe_degradations_words() -> None:
    assert describe_degradations([]) == "clear view"
    assert describe_degradations(["overexposure", "motion_blur"]) == "overexposure, motion blur"


def _sample(context: tuple[str, ...]) -> VqaSample:
    prompt = load_prompt()
    user = prompt.user_text(MotionContext(context), NAMES)
    return VqaSample("c/000001", Path("x.jpg"), prompt.system, user, "{}", context, "c", 1)


def test_without_context_gives_the_text_the_backend_sends_without_one() -> None:
    s = _sample(("Trachea", "RMB"))
    got = without_context(s)
    assert got.context == ()
    assert got.user == load_prompt().user_text(None, NAMES)
    assert context_sentence(None) in got.user and "Trachea → RMB" not in got.user
    assert without_context(got) == got


def test_without_context_refuses_a_text_without_the_sentence() -> None:
    s = _sample(("Trachea", "RMB"))
    broken = VqaSample(s.id, s.image, s.system, "no context here", s.answer, s.context,
                       s.case, s.frame)
    with pytest.raises(InvalidRecords, match="motion context sentence"):
        without_context(broken)


def test_messages_are_the_served_form_of_the_backend_request() -> None:
    s = _sample(("RMB",))
    msgs = s.messages()
    assert msgs[0] == {"role": "system", "content": [{"type": "text", "text": s.system}]}
    assert msgs[1]["content"] == [{"type": "image"}, {"type": "text", "text": s.user}]


def _export(tmp_path: Path, records: list[dict]) -> Path:
    (tmp_path / "manifest.json").write_text("{}")
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "a.jpg").write_bytes(b"jpeg")
    (tmp_path / "train.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    return tmp_path


def _record(**over: object) -> dict:
    prompt = load_prompt()
    rec = {"id": "c/000003", "image": "images/a.jpg", "case": "c", "frame": 3,
           "motion_context": ["Trachea"], "degradations": ["fluid"],
           "conversations": [
               {"from": "system", "value": prompt.system},
               {"from": "human", "value": "<image>\n" + prompt.user_text(
                   MotionContext(("Trachea",)), NAMES)},
               {"from": "gpt", "value": Answer(branch="RMB", insertion_depth=0.5,
                                               description="x").model_dump_json()}]}
    rec.update(over)
    return rec


def test_read_export_gives_compact_answers_and_the_user_text(tmp_path: Path) -> None:
    (s,) = read_export(_export(tmp_path, [_record()]))
    assert s.answer == ('{"branch":"RMB","insertion_depth":0.5,"landmarks":[],'
                        '"description":"fluid"}')
    assert s.user.startswith("This is a 448x448") and s.context == ("Trachea",)
    assert s.image == tmp_path / "images" / "a.jpg" and s.frame == 3
    (raw,) = read_export(tmp_path, compact=False)
    assert json.loads(raw.answer)["description"] == "x"


@pytest.mark.parametrize(("record", "message"), [
    (_record(image="images/missing.jpg"), "is missing"),
    (_record(conversations=[{"from": "gpt", "value": "{}"}]), "human and a gpt turn"),
    (_record(conversations=[{"from": "human", "value": "no image mark"},
                            {"from": "gpt", "value": "{}"}]), "does not start with"),
    (_record(conversations=[{"from": "human", "value": "<image>\nq"},
                            {"from": "gpt", "value": '{"branch": 3}'}]), "answer schema"),
])
def test_read_export_names_the_bad_record(tmp_path: Path, record: dict, message: str) -> None:
    with pytest.raises(InvalidRecords, match=message):
        read_export(_export(tmp_path, [record]))


def test_read_export_refuses_a_folder_that_is_no_export(tmp_path: Path) -> None:
    with pytest.raises(InvalidRecords, match="not a `breathvl vqa export` folder"):
        read_export(tmp_path)


def test_the_plan_shares_no_seed_with_the_bench_or_the_perception_models() -> None:
    from bench.case_sets import SETS
    from breathvl.training.cases import default_plan as perception_plan

    plan = default_plan()
    seeds = {s.seed for s in (*plan.train, *plan.eval)}
    bench = {c.seed for cases in SETS.values() for c in cases}
    pp = perception_plan()
    perception = {s.seed for s in (*pp.train, *pp.eval)}
    assert not seeds & bench and not seeds & perception
    assert bench <= {s for r in RESERVED_SEEDS for s in r}
    assert not {s.seed for s in plan.train} & {s.seed for s in plan.eval}
    assert {s.scope for s in plan.train} == {"varied", "renderer"}
    assert {s.scope for s in plan.eval} == {"renderer"}
    assert not any(s.depth for s in (*plan.train, *plan.eval))


def test_check_plan_refuses_bench_seeds_and_shared_seeds() -> None:
    case = CaseSpec("p", 205, 10, 5.0, "default")
    with pytest.raises(InvalidPlan, match=r"\[205\] belong to the tracking bench"):
        check_plan(VlmPlan((case,), ()))
    other = CaseSpec("q", 3001, 10, 5.0, "default")
    with pytest.raises(InvalidPlan, match="both training and evaluation"):
        check_plan(VlmPlan((other,), (other,)))


def test_branch_list_is_read_back_and_a_shorter_one_keeps_what_the_answer_needs() -> None:
    import numpy as np

    from breathvl.vlm.records import branch_list, with_fewer_branches

    prompt = load_prompt()
    names = ("Trachea", "RMB", "LMB", "RUL", "RIB", "LB1+2.a.1", "RB1", "RB2", "RB3", "RB4")
    ctx = ("Trachea", "RMB")
    answer = ('{"branch":"RIB","insertion_depth":0.4,"landmarks":[{"name":"RB4","x":16,'
              '"y":32}],"description":"clear view"}')
    s = VqaSample("c/1", Path("x.jpg"), prompt.system,
                  prompt.user_text(MotionContext(ctx), names), answer, ctx, "c", 1)
    assert branch_list(s, prompt) == list(names)
    rng = np.random.default_rng(0)
    lengths = set()
    for _ in range(20):
        short = with_fewer_branches(s, prompt, rng, keep=(0.0, 0.5))
        assert short is not None and short.answer == s.answer and short.context == ctx
        kept = branch_list(short, prompt)
        assert kept is not None and {"Trachea", "RMB", "RIB", "RB4"} <= set(kept)
        assert kept == [n for n in names if n in kept]  # in the tree's order
        lengths.add(len(kept))
    assert len(lengths) > 2 and max(lengths) < len(names)
    other = VqaSample("c/1", Path("x.jpg"), "", "another prompt's text", answer, ctx, "c", 1)
    assert branch_list(other, prompt) is None and with_fewer_branches(other, prompt, rng) is None


def _case_sample(case: str, frame: int, context: tuple[str, ...], branch: str) -> VqaSample:
    prompt = load_prompt()
    answer = f'{{"branch":"{branch}","insertion_depth":0.4,"landmarks":[],"description":"x"}}'
    return VqaSample(f"{case}/{frame}", Path("x.jpg"), prompt.system,
                     prompt.user_text(MotionContext(context), NAMES), answer, context, case,
                     frame)


def test_misleading_contexts_come_from_the_same_case_and_point_elsewhere() -> None:
    import numpy as np

    from breathvl.vlm.records import misleading_contexts

    samples = [
        _case_sample("a", 0, (), "Trachea"),
        _case_sample("a", 1, ("Trachea",), "Trachea"),
        _case_sample("a", 2, ("Trachea", "RMB"), "RMB"),
        _case_sample("a", 3, ("Trachea", "RMB", "RUL"), "RUL"),
        _case_sample("b", 0, ("Trachea",), "LMB"),  # the only one of its case
    ]
    rng = np.random.default_rng(0)
    seen: dict[int, set[tuple[str, ...]]] = {i: set() for i in range(len(samples))}
    for _ in range(30):
        got = misleading_contexts(samples, rng)
        assert got[0] is None and got[4] is None  # no context; no other of case b
        for i in (1, 2, 3):
            ctx = got[i]
            assert ctx is not None and ctx in {s.context for s in samples[1:4]}
            truth = json.loads(samples[i].answer)["branch"]
            assert ctx[-1] != truth and ctx[-1] != samples[i].context[-1]
            seen[i].add(ctx)
    assert seen[1] == {("Trachea", "RMB"), ("Trachea", "RMB", "RUL")}  # drawn, not fixed


def test_with_other_context_changes_the_context_sentence_only() -> None:
    from breathvl.vlm.records import with_other_context

    prompt = load_prompt()
    s = _case_sample("a", 3, ("Trachea", "RMB", "RUL"), "RUL")
    got = with_other_context(s, ("Trachea", "LMB"), prompt)
    assert got is not None
    assert got.context == ("Trachea", "LMB") and got.answer == s.answer
    assert got.user == prompt.user_text(MotionContext(("Trachea", "LMB")), NAMES)
    assert context_sentence(MotionContext(("Trachea", "LMB"))) in got.user
    other = VqaSample("c/1", Path("x.jpg"), "", "another prompt's text", s.answer, s.context,
                      "c", 1)
    assert with_other_context(other, ("Trachea",), prompt) is None


def test_pick_takes_the_misleading_context_for_its_share_of_the_samples() -> None:
    import numpy as np

    from breathvl.vlm.data import Encoded, pick

    def enc(wrong: bool) -> Encoded:
        return Encoded(("with", None), ("without", None), {}, 0, None, ("fewer", None),
                       ("wrong", None) if wrong else None)

    data = [enc(True), enc(False)]
    rng = np.random.default_rng(0)
    kinds = [item[0] for _ in range(500) for item in pick(data, [0, 1], rng, 0.2, 0.5, 0.25)]
    first, second = kinds[0::2], kinds[1::2]
    assert "wrong" not in second  # no misleading context: never taken
    share = first.count("wrong") / len(first)
    assert 0.15 < share < 0.25  # 0.25 of the 0.8 with a context
    assert first.count("without") / len(first) == pytest.approx(0.2, abs=0.05)
    with pytest.raises(ValueError, match="wrong_context_fraction"):
        pick(data, [0], rng, 0.2, 0.5, 1.5)
    # without the misleading share, the batches are those of before it existed
    a = pick(data, [0, 1, 0, 1], np.random.default_rng(3), 0.3, 0.5)
    b = pick(data, [0, 1, 0, 1], np.random.default_rng(3), 0.3, 0.5, 0.0)
    assert [x[0] for x in a] == [x[0] for x in b]
