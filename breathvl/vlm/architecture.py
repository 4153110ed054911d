"""The architecture: a LLaVA-style vision-language model of ``transformers``' own
classes, built from configurations (no pretrained weights).

``LlavaForConditionalGeneration``: a SigLIP vision tower (``SiglipVisionModel``), the
LLaVA projector (two linear layers, GELU) and a Llama causal language model, with
:class:`~transformers.LlavaProcessor` (a SigLIP image processor: resize to
``image_size``, scale to [-1, 1]; the tokenizer of :mod:`breathvl.vlm.tokenizer`;
the chat template). Every image feature (one per ``patch_size`` patch, the last
vision layer, no CLS token) becomes one ``<image>`` token of the prompt.

This is the family ``transformers serve`` serves as an image-text-to-text model, on
CPU, for ``image_url`` chat messages (the probe of issue 28 and
``tests/integration/test_vlm_serve.py``). :data:`SMALL` is the shipped model's size;
:data:`TINY` is for tests (a randomly initialized checkpoint of the same family, for
``breathvl vlm train --base``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from breathvl.vlm.tokenizer import CHAT_TEMPLATE


@dataclass(frozen=True)
class ModelSpec:
    """The sizes of a model built from scratch.

    Attributes:
        image_size: side of the image the vision tower sees, px (the backend's
            448-px frame is resized to it by the processor).
        patch_size: vision patch side, px; (image_size / patch_size)² image tokens.
        vision_hidden, vision_layers, vision_heads, vision_mlp: the SigLIP encoder.
        text_hidden, text_layers, text_heads, text_mlp: the Llama decoder.
        max_positions: longest sequence, prompt and answer, in tokens.
    """

    image_size: int = 96
    patch_size: int = 12
    vision_hidden: int = 192
    vision_layers: int = 4
    vision_heads: int = 4
    vision_mlp: int = 768
    text_hidden: int = 256
    text_layers: int = 4
    text_heads: int = 4
    text_mlp: int = 768
    max_positions: int = 1024

    def __post_init__(self) -> None:
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} is not a multiple of "
                             f"patch_size {self.patch_size}")

    @property
    def image_tokens(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    def to_dict(self) -> dict[str, int]:
        return asdict(self)


SMALL = ModelSpec()
"""The shipped model's size (about 6 M parameters)."""
TINY = ModelSpec(image_size=32, patch_size=8, vision_hidden=32, vision_layers=1,
                 vision_heads=2, vision_mlp=64, text_hidden=32, text_layers=1, text_heads=2,
                 text_mlp=64, max_positions=1024)
"""For tests: a model of the same family in well under a second per step."""


def build_processor(tokenizer: Any, spec: ModelSpec) -> Any:
    """The ``LlavaProcessor`` of a model of ``spec`` with ``tokenizer``
    (:func:`breathvl.vlm.tokenizer.wrap_tokenizer`)."""
    from transformers import LlavaProcessor
    from transformers.models.siglip.image_processing_pil_siglip import SiglipImageProcessorPil

    images = SiglipImageProcessorPil(size={"height": spec.image_size, "width": spec.image_size})
    return LlavaProcessor(image_processor=images, tokenizer=tokenizer,
                          patch_size=spec.patch_size, vision_feature_select_strategy="full",
                          num_additional_image_tokens=0, chat_template=CHAT_TEMPLATE)


def build_model(tokenizer: Any, spec: ModelSpec, seed: int = 0) -> Any:
    """A randomly initialized ``LlavaForConditionalGeneration`` of ``spec`` for
    ``tokenizer``, with its generation settings (greedy, ends at ``</s>``)."""
    import torch
    from transformers import (
        GenerationConfig,
        LlamaConfig,
        LlavaConfig,
        LlavaForConditionalGeneration,
        SiglipVisionConfig,
    )

    vision = SiglipVisionConfig(
        hidden_size=spec.vision_hidden, intermediate_size=spec.vision_mlp,
        num_hidden_layers=spec.vision_layers, num_attention_heads=spec.vision_heads,
        image_size=spec.image_size, patch_size=spec.patch_size, vision_use_head=False)
    ids = {"bos_token_id": tokenizer.bos_token_id, "eos_token_id": tokenizer.eos_token_id,
           "pad_token_id": tokenizer.pad_token_id}
    text = LlamaConfig(
        vocab_size=len(tokenizer), hidden_size=spec.text_hidden,
        intermediate_size=spec.text_mlp, num_hidden_layers=spec.text_layers,
        num_attention_heads=spec.text_heads, num_key_value_heads=spec.text_heads,
        max_position_embeddings=spec.max_positions, tie_word_embeddings=True, **ids)
    config = LlavaConfig(
        vision_config=vision, text_config=text,
        image_token_index=tokenizer.convert_tokens_to_ids(tokenizer.image_token),
        vision_feature_select_strategy="full", vision_feature_layer=-1,
        projector_hidden_act="gelu", tie_word_embeddings=True)
    torch.manual_seed(seed)
    model = LlavaForConditionalGeneration(config)
    model.generation_config = GenerationConfig(do_sample=False, max_new_tokens=128, **ids)
    return model


def parameter_count(model: Any) -> int:
    return int(sum(p.numel() for p in model.parameters()))
