"""LiamAgent: run LIAM one step at a time on its key/value cache (DESIGN 1.8).

`reset(instruction)` encodes the language once; each `act(frame, semantic_map, previous_action)` appends
the tokens of the new step (frame t, map t and the action token of a_{t-1}) and runs every layer only for
them against the cached keys and values. The outputs equal the full forward pass over the episode so far.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from liam_hf.modeling.modeling_liam import LiamCache, LiamForActionPrediction
from liam_hf.processing.processing_liam import ACTIONS, NUM_REAL_ACTIONS, OBJECTS, PAD_ACTION_ID, action_id


@dataclass
class AgentStep:
    """One decision of the agent.

    Args:
        action: the predicted action's discrete name (argmax over the 13 real classes; never `<<pad>>`).
        action_logits: (14,) logits of the step, as the full forward pass gives them.
        object: the predicted object class (argmax over the 82 classes).
        progress: predicted goal progress in [0, 1].
        step: index t of the step.
    """

    action: str
    action_logits: torch.Tensor
    object: str
    progress: float
    step: int

    @property
    def action_id(self) -> int:
        """Id of `action` (DESIGN 6.1)."""
        return ACTIONS.index(self.action)

    @property
    def is_stop(self) -> bool:
        """True when the agent chose `<<stop>>`."""
        return self.action == "<<stop>>"


class LiamAgent:
    """Step-by-step LIAM policy for one episode at a time.

    Args:
        model: a LiamForActionPrediction (put in eval mode by the agent).
        processor: the LiamProcessor that matches it (tokenisation, image preprocessing, map pooling).
    """

    def __init__(self, model: LiamForActionPrediction, processor: Any) -> None:
        self.model = model.eval()
        self.processor = processor
        self._cache: LiamCache | None = None
        self._last_action_id: int | None = None
        self._step = 0

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @property
    def step(self) -> int:
        """Number of steps taken since `reset`."""
        return self._step

    @torch.no_grad()
    def reset(self, instruction: str | list[str]) -> None:
        """Start an episode: tokenise and encode the instruction (goal first, then step sentences) once."""
        batch = self.processor(instructions=[instruction], return_tensors="pt")
        inputs = {"input_ids": batch["input_ids"].to(self.device)}
        if "text_attention_mask" in batch:
            inputs["text_attention_mask"] = batch["text_attention_mask"].to(self.device)
        out = self.model(**inputs, use_cache=True)
        self._cache = out.past_key_values
        self._last_action_id = None
        self._step = 0

    def _frame_input(self, frame: Any) -> dict[str, torch.Tensor]:
        config = self.model.config
        if not config.use_images:
            if frame is not None:
                raise ValueError("this model has use_images=False; call act(frame=None, ...)")
            return {}
        if frame is None:
            raise ValueError("act() needs the current frame (a PIL image or an HxWx3 uint8 array)")
        size = config.image_size
        if (
            isinstance(frame, torch.Tensor)
            and frame.dtype.is_floating_point
            and tuple(frame.shape) == (3, size, size)
        ):
            pixels = frame.unsqueeze(0)  # already CLIP-preprocessed
        else:
            pixels = self.processor.preprocess_images([frame], where=f"frame of step {self._step}")
        return {"pixel_values": pixels.unsqueeze(0).to(self.device, torch.float32)}

    def _map_input(self, semantic_map: Any) -> dict[str, torch.Tensor]:
        config = self.model.config
        if not config.use_map:
            if semantic_map is not None:
                raise ValueError("this model has use_map=False; call act(..., semantic_map=None)")
            return {}
        if semantic_map is None:
            raise ValueError(f"act() needs the semantic map of step {self._step} (C, H, W) (use_map=True)")
        if isinstance(semantic_map, torch.Tensor):
            semantic_map = semantic_map.detach().cpu().numpy()
        semantic_map = np.asarray(semantic_map)
        if semantic_map.ndim != 3:
            raise ValueError(
                f"semantic_map of step {self._step} must have shape (C, H, W); got {tuple(semantic_map.shape)}"
            )
        pooled = self.processor.preprocess_maps(
            semantic_map[None], where=f"semantic map of step {self._step}"
        )
        return {"maps": pooled.unsqueeze(0).to(self.device, torch.float32)}

    @torch.no_grad()
    def act(
        self, frame: Any = None, semantic_map: Any = None, previous_action: str | int | None = None
    ) -> AgentStep:
        """Choose the action of the next step.

        Args:
            frame: the current egocentric frame (PIL image, HxWx3 uint8 array, or a CLIP-preprocessed (3, S, S)
                tensor); None when the model has use_images=False.
            semantic_map: the map of this step, (C, H, W) with H, W multiples of 60; None when use_map=False.
            previous_action: a_{t-1} (name or id) to feed instead of the agent's own previous prediction
                (teacher forcing); must be None at the first step.
        """
        if self._cache is None:
            raise RuntimeError("call reset(instruction) before act()")
        if self._step == 0:
            if previous_action is not None:
                raise ValueError("previous_action was given at step 0, where there is no previous action")
            prev_id = PAD_ACTION_ID  # the slot of step 0 holds no action token
        elif previous_action is not None:
            if isinstance(previous_action, str):
                prev_id = action_id(previous_action, f"previous_action of step {self._step}")
            else:
                prev_id = int(previous_action)
                if not 0 <= prev_id < NUM_REAL_ACTIONS:
                    raise ValueError(
                        f"previous_action of step {self._step} must be an action id in [0, {NUM_REAL_ACTIONS}); "
                        f"got {prev_id}"
                    )
        else:
            prev_id = self._last_action_id
        inputs = {**self._frame_input(frame), **self._map_input(semantic_map)}
        previous = torch.tensor([[prev_id]], dtype=torch.long, device=self.device)
        out = self.model(**inputs, previous_action_ids=previous, past_key_values=self._cache, use_cache=True)
        self._cache = out.past_key_values
        logits = out.action_logits[0, -1].float().cpu()
        chosen = int(logits[:NUM_REAL_ACTIONS].argmax())
        self._last_action_id = chosen
        step = AgentStep(
            action=ACTIONS[chosen],
            action_logits=logits,
            object=OBJECTS[int(out.object_logits[0, -1].argmax())],
            progress=float(out.progress[0, -1]),
            step=self._step,
        )
        self._step += 1
        return step
