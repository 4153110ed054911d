"""The model's own tokenizer, trained with ``tokenizers`` on the prompts and answers.

Byte-level BPE (any text can be encoded, and decoding gives the text back exactly),
with a pre-tokenizer that splits the text into pieces BPE never merges across:

- *names*: a capital letter and what may follow in a SPEC.md branch name
  (``RB10``, ``LB1+2.a.1``, ``Trachea``), with the separator before it when that is
  ``", "``, ``" → "`` or a space (the branch list, the motion context);
- *numbers*: ``0.25``, ``448`` (the answer's depth and coordinates);
- everything between: the prompt's fixed wording and the answer's JSON punctuation.

Trained on the training prompts, BPE then turns every branch name, number and
stretch of fixed wording into one token: a prompt of about 3,700 characters (120
branch names) becomes about 250 tokens, an answer about 15 to 40. That keeps a
small model fast on 2 cores, and the branch it answers is one token, the one the
motion context spells (without its separator). A new prompt file needs a new
tokenizer, as it needs a new model.

The special tokens (:data:`SPECIAL_TOKENS`): padding, the start and end of a
conversation, the image placeholder (which the processor repeats once per image
feature) and the three role markers of :data:`CHAT_TEMPLATE`.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

PAD, BOS, EOS, IMAGE = "<pad>", "<s>", "</s>", "<image>"
SYSTEM, USER, ASSISTANT = "<|system|>", "<|user|>", "<|assistant|>"
SPECIAL_TOKENS = (PAD, BOS, EOS, IMAGE, SYSTEM, USER, ASSISTANT)

PIECE_PATTERN = r"(?:, | → | )?[A-Z][A-Za-z0-9+]*(?:\.[A-Za-z0-9+]+)*|\d+(?:\.\d+)?"
"""The pieces of the module docstring (names, numbers); the text between two is a
piece of its own."""

CHAT_TEMPLATE = (
    "{{ bos_token }}"
    "{% for m in messages %}"
    "{% if m['role'] == 'system' %}" + SYSTEM + "{% elif m['role'] == 'user' %}" + USER
    + "{% else %}" + ASSISTANT + "{% endif %}"
    "{% if m['content'] is string %}{{ m['content'] }}{% else %}"
    "{% for c in m['content'] %}{% if c['type'] == 'image' %}" + IMAGE
    + "{% elif c['type'] == 'text' %}{{ c['text'] }}{% endif %}{% endfor %}{% endif %}"
    "{% if m['role'] == 'assistant' %}{{ eos_token }}{% endif %}"
    "{% endfor %}"
    "{% if add_generation_prompt %}" + ASSISTANT + "{% endif %}")
"""The chat template (Jinja, as ``transformers`` renders it): ``<s>``, then per turn
its role marker and its text (an image part as ``<image>``), an assistant turn
closed by ``</s>``; the generation prompt is the assistant marker."""

DEFAULT_VOCAB_SIZE = 4096


def train_tokenizer(texts: Iterable[str], vocab_size: int = DEFAULT_VOCAB_SIZE) -> Any:
    """A ``tokenizers.Tokenizer`` (module docstring) trained on ``texts``."""
    from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(PIECE_PATTERN), behavior="isolated"),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
    ])
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS),
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
                                  show_progress=False)
    tok.train_from_iterator(texts, trainer)
    return tok


def wrap_tokenizer(tok: Any) -> Any:
    """The trained tokenizer as a ``transformers`` tokenizer (its special tokens set,
    no clean-up of spaces on decoding: the answer must come back exactly)."""
    from transformers import PreTrainedTokenizerFast

    return PreTrainedTokenizerFast(
        tokenizer_object=tok, bos_token=BOS, eos_token=EOS, pad_token=PAD,
        extra_special_tokens={"image_token": IMAGE}, clean_up_tokenization_spaces=False,
        additional_special_tokens=[SYSTEM, USER, ASSISTANT], model_max_length=1024)
