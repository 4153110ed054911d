"""The model's own tokenizer, trained with ``tokenizers`` on the prompts and answers.

Byte-level BPE (any text can be encoded, and decoding gives the text back exactly),
with a pre-tokenizer that splits the text into pieces BPE never merges across:

- *names*: a capital letter and what may follow in a SPEC.md branch name
  (``RB10``, ``LB1+2.a.1``, ``Trachea``) where a name is answered or told, without
  what precedes it: after a quote (the answer's ``"branch":"RMB"``) or after a space
  that follows neither a comma nor a colon (the motion context's ``Trachea → RMB``,
  and the few capitalized words of the fixed wording). A branch is then the same
  token in the motion context and in the answer, so answering the context's last
  branch is copying a token;
- *numbers*: ``0.25``, ``448`` (the answer's depth and coordinates), not the digits
  of a name;
- everything between: the prompt's fixed wording and the answer's JSON punctuation,
  and the patient's branch list (names after ``", "`` or ``": "`` are not pieces of
  their own).

Trained on the distinct texts of the training samples (each prompt, answer and
system text once) with a pair merged only when it occurs :data:`DEFAULT_MIN_FREQUENCY`
times or more, BPE turns every answered name, number and stretch of fixed wording
into one token, and the branch list into chunks of names that many trees share (a
subtree's names in tree order), never into a token of one patient's list (which
would tell the model which case a frame comes from, and be missing on a new tree):
a prompt of about 3,700 characters (120 branch names) becomes about 40 tokens, on
the training trees and on unseen ones alike, an answer about 10 to 40. That keeps a
small model fast on 2 cores, and the branch it answers is one token, the one the
motion context spells. A new prompt file needs a new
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

PIECE_PATTERN = (r'(?:(?<=[^,:] )|(?<="))[A-Z][A-Za-z0-9+]*(?:\.[A-Za-z0-9+]+)*'
                 r"|(?<![A-Za-z0-9+.])\d+(?:\.\d+)?")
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
DEFAULT_MIN_FREQUENCY = 50
"""A pair is merged when it occurs this often in the distinct training texts."""


def train_tokenizer(texts: Iterable[str], vocab_size: int = DEFAULT_VOCAB_SIZE,
                    min_frequency: int = DEFAULT_MIN_FREQUENCY) -> Any:
    """A ``tokenizers.Tokenizer`` (module docstring) trained on ``texts`` (give each
    distinct text once: :func:`breathvl.vlm.train.tokenizer_texts`)."""
    from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(PIECE_PATTERN), behavior="isolated"),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
    ])
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, min_frequency=min_frequency,
                                  special_tokens=list(SPECIAL_TOKENS),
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
