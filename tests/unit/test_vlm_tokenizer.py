"""The VLM's tokenizer (``tokenizers``, the vlm extra): exact round trips, one token per
branch name and per answer number once trained, the chat template's layout, and a
prompt whose tokens do not change when the answer follows."""

from __future__ import annotations

import pytest

pytest.importorskip("tokenizers", reason="the vlm extra (tokenizers, transformers) is not "
                                         "installed: pip install -e '.[vlm]'")
pytest.importorskip("transformers", reason="the vlm extra is not installed")

from breathvl.semantic.context import MotionContext  # noqa: E402
from breathvl.semantic.prompts import load_prompt  # noqa: E402
from breathvl.vlm.records import VqaSample, without_context  # noqa: E402
from breathvl.vlm.tokenizer import (  # noqa: E402
    ASSISTANT,
    BOS,
    EOS,
    IMAGE,
    SPECIAL_TOKENS,
    SYSTEM,
    USER,
    train_tokenizer,
    wrap_tokenizer,
)
from breathvl.vlm.train import tokenizer_texts  # noqa: E402

NAMES = ("Trachea", "RMB", "LMB", "RUL", "RB1", "RB10", "RIB", "LB1+2", "LB1+2.a.1")
ANSWERS = ['{"branch":"RMB","insertion_depth":0.4,"landmarks":[{"name":"RUL","x":128,'
           '"y":336}],"description":"clear view"}',
           '{"branch":"RB10","insertion_depth":1.0,"landmarks":[],"description":"bubbles"}',
           '{"branch":"LB1+2.a.1","insertion_depth":0.1,"landmarks":[{"name":"RB1","x":16,'
           '"y":448}],"description":"motion blur, fluid"}']


def _samples() -> list[VqaSample]:
    prompt = load_prompt()
    out = []
    for i, ctx in enumerate([("Trachea", "RMB"), ("RMB", "RUL", "RB1"), ()]):
        out.append(VqaSample(f"c/{i}", None, prompt.system,  # type: ignore[arg-type]
                             prompt.user_text(MotionContext(ctx), NAMES), ANSWERS[i], ctx,
                             "c", i))
    return out


@pytest.fixture(scope="module")
def tok():  # type: ignore[no-untyped-def]
    return wrap_tokenizer(train_tokenizer(tokenizer_texts(_samples()) * 30, vocab_size=2000,
                                          min_frequency=2))


def test_decoding_gives_the_text_back_exactly(tok) -> None:  # type: ignore[no-untyped-def]
    for text in [*ANSWERS, _samples()[0].user, "unseen: RB99.z → Ünïcode 3.14159 {\"a\":[]}"]:
        assert tok.decode(tok.encode(text, add_special_tokens=False)) == text


def test_branch_names_and_answer_numbers_are_single_tokens(tok) -> None:  # type: ignore[no-untyped-def]
    pieces = tok.tokenize(ANSWERS[0])
    assert "RMB" in pieces and "RUL" in pieces and "0.4" in pieces and "336" in pieces
    assert "LB1+2.a.1" in tok.tokenize(ANSWERS[2])
    # a name of the motion context is the token the answer spells; the branch list is
    # not split into names (its pieces are chunks of names)
    user = tok.tokenize(_samples()[1].user)
    assert ["RMB", "ĠâĨĴĠ", "RUL", "ĠâĨĴĠ", "RB1"] == user[user.index("RMB"):][:5]
    assert ",ĠRB10" not in user and sum(",Ġ" in t for t in user) < len(NAMES) - 1


def test_the_prompt_is_short(tok) -> None:  # type: ignore[no-untyped-def]
    s = _samples()[0]
    n = len(tok.encode(s.user, add_special_tokens=False))
    assert n < len(s.user) / 12  # the fixed wording merges into few tokens


def test_special_tokens_are_single_and_no_bos_is_added(tok) -> None:  # type: ignore[no-untyped-def]
    for t in SPECIAL_TOKENS:
        assert tok.tokenize(t) == [t]
    assert tok.encode("RMB", add_special_tokens=True) == tok.encode("RMB",
                                                                    add_special_tokens=False)
    assert tok.image_token == IMAGE and tok.bos_token == BOS and tok.eos_token == EOS


def test_chat_template_lays_out_system_image_text_and_generation_prompt(tok) -> None:  # type: ignore[no-untyped-def]
    from breathvl.vlm.architecture import TINY, build_processor

    proc = build_processor(tok, TINY)
    s = without_context(_samples()[0])
    text = proc.apply_chat_template(s.messages(), add_generation_prompt=True, tokenize=False)
    assert text == f"{BOS}{SYSTEM}{s.system}{USER}{IMAGE}{s.user}{ASSISTANT}"
    served = [{"role": "system", "content": s.system},
              {"role": "user", "content": [{"type": "image", "url": "data:,"},
                                           {"type": "text", "text": s.user}]}]
    assert proc.apply_chat_template(served, add_generation_prompt=True, tokenize=False) == text


def test_a_pair_seen_less_than_min_frequency_times_is_not_merged() -> None:
    rare = ["Trachea, RMB, QQQ"] + ["Trachea, RMB, LMB"] * 5
    tok = wrap_tokenizer(train_tokenizer(rare, vocab_size=500, min_frequency=3))
    assert len(tok.tokenize("Trachea, RMB, LMB")) == 1  # 5 times: one token
    assert len(tok.tokenize("Trachea, RMB, QQQ")) > 1  # QQQ once: not merged with the rest


def test_tokenizer_texts_hold_each_prompt_and_answer_once_and_the_system_text_per_prompt(
        ) -> None:
    samples = _samples()
    texts = tokenizer_texts(samples * 3)
    users = {t for s in samples for t in (s.user, without_context(s).user)}
    assert len(users) == 3  # two contexts and the unknown one (the third sample has none)
    assert sorted(t for t in texts if t in users) == sorted(users)
    assert sorted(t for t in texts if t in ANSWERS) == sorted(ANSWERS)
    assert texts.count(samples[0].system) == len(users)


def test_branch_tokens_mark_the_branch_value_and_weigh_it_in_the_loss(tok) -> None:  # type: ignore[no-untyped-def]
    import torch

    from breathvl.vlm.data import branch_tokens, collate

    answer = ANSWERS[2]
    ids = torch.tensor(tok.encode(answer, add_special_tokens=False) + [tok.eos_token_id])
    marked = branch_tokens(tok, answer, ids)
    assert tok.decode(ids[marked]) == "LB1+2.a.1"
    # an answer whose tokens are not the ones given: nothing is marked
    assert not branch_tokens(tok, answer, ids.flip(0)).any()
    labels = ids.clone()
    batch = collate([(ids, labels, {}, marked)], tok.pad_token_id, branch_weight=5.0)
    w = batch["label_weights"][0]
    assert w[marked].tolist() == [5.0] * int(marked.sum()) and set(w[~marked].tolist()) == {1.0}
