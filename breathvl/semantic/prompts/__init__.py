"""The versioned BREA-VL prompt files and the messages they render for one frame.

A prompt file (JSON, one per version; ``brea-vl-v1.json`` is the default, shipped as
package data) holds:

- ``version``: the prompt's name and version (``brea-vl-v1``);
- ``answer_schema``: ``{"name": ..., "version": N}``, the ``response_format``
  schema name and the :data:`breathvl.semantic.answer.SCHEMA_VERSION` the prompt
  was written for (a mismatch is refused);
- ``image_size``: the side of the image the model sees (must be
  :data:`~breathvl.semantic.answer.MODEL_IMAGE_SIZE`);
- ``system``: the system message (empty: none is sent);
- ``user``: the user text, a :class:`string.Template` with ``${motion_context}``
  (required), ``${branch_names}`` and ``${image_size}``.

The same text is what ``breathvl vqa export`` writes into the fine-tuning
conversations (:meth:`PromptTemplate.user_text`), so the model is served the prompt
it was trained on.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from string import Template
from typing import Any

from breathvl.errors import InvalidPrompt
from breathvl.semantic.answer import MODEL_IMAGE_SIZE, SCHEMA_VERSION
from breathvl.semantic.context import MotionContext

DEFAULT_PROMPT = "brea-vl-v1.json"
"""The prompt file used when none is configured (in this package)."""

_PLACEHOLDERS = frozenset({"motion_context", "branch_names", "image_size"})
_SCHEMA_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def context_sentence(context: MotionContext | None) -> str:
    """The motion-context sentence of the prompt, ending with one full stop
    (:meth:`MotionContext.text`; no context = the "unknown" sentence)."""
    text = (context if context is not None else MotionContext()).text()
    return text.rstrip(".") + "."


@dataclass(frozen=True)
class PromptTemplate:
    """One prompt file, checked.

    Attributes:
        version: the file's ``version`` (``brea-vl-v1``).
        schema_name: ``response_format.json_schema.name``.
        system: the system message ("" = none).
        user: the user text template (:class:`string.Template` syntax).
        source: where it was read from (path or package resource), for messages.
    """

    version: str
    schema_name: str
    system: str
    user: str
    source: str

    def user_text(self, context: MotionContext | None, branch_names: Sequence[str]) -> str:
        """The user text for a frame: the three tasks, the motion-context sentence and
        the patient's branch names."""
        return Template(self.user).substitute(
            motion_context=context_sentence(context), branch_names=", ".join(branch_names),
            image_size=str(MODEL_IMAGE_SIZE))

    def messages(self, image_url: str, context: MotionContext | None,
                 branch_names: Sequence[str]) -> list[dict[str, Any]]:
        """OpenAI chat ``messages`` for one frame: the system message (when the file
        has one), then one user message with the image (``image_url`` content part,
        typically a ``data:image/jpeg;base64,...`` URL) followed by the text."""
        out: list[dict[str, Any]] = []
        if self.system:
            out.append({"role": "system", "content": self.system})
        out.append({"role": "user", "content": [
            {"type": "image_url", "image_url": {"url": image_url}},
            {"type": "text", "text": self.user_text(context, branch_names)},
        ]})
        return out


def load_prompt(path: str | Path | None = None) -> PromptTemplate:
    """The prompt file at ``path`` (``None``: the packaged :data:`DEFAULT_PROMPT`).

    Raises:
        InvalidPrompt: the file is missing, not JSON, or its fields are wrong.
    """
    if path is None:
        source = f"breathvl.semantic.prompts/{DEFAULT_PROMPT}"
        try:
            raw = (resources.files(__name__) / DEFAULT_PROMPT).read_text(encoding="utf-8")
        except OSError as e:  # a broken install: the package data is missing
            raise InvalidPrompt(f"the packaged prompt {source} is missing ({e}); reinstall "
                                "breathvl") from None
    else:
        source = str(path)
        try:
            raw = Path(path).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise InvalidPrompt(f"cannot read the prompt file {source}: {e}") from None
    try:
        doc = json.loads(raw)
    except json.JSONDecodeError as e:
        raise InvalidPrompt(f"the prompt file {source} is not JSON: {e}") from None
    return _checked(doc, source)


def _checked(doc: object, source: str) -> PromptTemplate:
    problems: list[str] = []
    if not isinstance(doc, dict):
        raise InvalidPrompt(f"the prompt file {source} must hold a JSON object")
    for key in ("version", "user"):
        if not isinstance(doc.get(key), str) or not doc[key].strip():
            problems.append(f"'{key}' must be a non-empty string")
    system = doc.get("system", "")
    if not isinstance(system, str):
        problems.append("'system' must be a string")
    schema = doc.get("answer_schema")
    name = schema.get("name") if isinstance(schema, dict) else None
    if not isinstance(name, str) or not _SCHEMA_NAME.match(name):
        problems.append("'answer_schema.name' must be 1-64 letters, digits, '_' or '-'")
    if not isinstance(schema, dict) or schema.get("version") != SCHEMA_VERSION:
        problems.append(f"'answer_schema.version' must be {SCHEMA_VERSION} (the answer "
                        "schema of this breathvl)")
    if doc.get("image_size", MODEL_IMAGE_SIZE) != MODEL_IMAGE_SIZE:
        problems.append(f"'image_size' must be {MODEL_IMAGE_SIZE}")
    user = doc.get("user")
    if isinstance(user, str):
        template = Template(user)
        if not template.is_valid():
            problems.append("'user' has a stray '$' (write '$$' for a dollar sign)")
        else:
            names = set(template.get_identifiers())
            if unknown := names - _PLACEHOLDERS:
                problems.append(f"'user' has unknown placeholders {sorted(unknown)}; known: "
                                f"{sorted(_PLACEHOLDERS)}")
            if "motion_context" not in names:
                problems.append("'user' must contain ${motion_context}")
    if problems:
        raise InvalidPrompt(f"the prompt file {source}: " + "; ".join(problems))
    return PromptTemplate(version=doc["version"], schema_name=str(name), system=str(system),
                          user=str(user), source=source)
