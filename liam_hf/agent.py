"""LiamAgent: run LIAM one step at a time on its key/value cache, for one episode or a batch in lockstep.

A thin layer over the model's own step-by-step API (`model.start_episode` / `model.step`, shipped with the
weights as remote code): the agent turns instructions, frames (PIL images or HxWx3 uint8 arrays) and
semantic maps ((C, H, W), H and W multiples of 60) into model inputs with the processor, and decisions back
into names. `reset(instruction)` encodes the language once; each `act(frame, semantic_map)` appends the
tokens of the new step (frame t, map t and the action token of a_{t-1}) and runs every layer only for them
against the cached keys and values, so the outputs equal the full forward pass over the episode so far.
`reset_batch` / `act_batch` do the same for B episodes at once, and `keep` drops finished ones.

The agent runs the model in eval mode without switching the caller's model: its train / eval mode before
and after every call is the caller's.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from liam_hf.modeling.modeling_liam import LiamEpisodes, LiamForActionPrediction, eval_mode
from liam_hf.packed_linear import PackedLinears, packing_available
from liam_hf.processing.processing_liam import STOP_ACTION


@dataclass
class AgentStep:
    """One decision of the agent.

    Args:
        action: the chosen action's discrete name (argmax over the real actions, or sampled when the
            agent samples; never `<<pad>>`).
        action_logits: (num_actions,) logits of the step, as the full forward pass gives them.
        object: the predicted object class (argmax over the object vocabulary).
        progress: predicted goal progress in [0, 1].
        step: index t of the step.
    """

    action: str
    action_logits: torch.Tensor
    object: str
    progress: float
    step: int
    action_id: int = -1  #: id of `action` in the model's action vocabulary

    @property
    def is_stop(self) -> bool:
        """True when the agent chose `<<stop>>`."""
        return self.action == STOP_ACTION


class LiamAgent:
    """Step-by-step LIAM policy.

    One episode (`reset` / `act`) or a batch in lockstep (`reset_batch` / `act_batch` / `keep`).

    Args:
        model: a LiamForActionPrediction (its train / eval mode is left as it is).
        processor: the LiamProcessor that matches it (tokenisation, image preprocessing, map pooling).
        do_sample: sample each action from softmax(logits / temperature) instead of the argmax.
        temperature: sampling temperature (> 0).
        seed: seed of the sampling generator (None: torch's default generator).
        pack_image_tower: encode each step's frames with the image tower's linears on prepacked oneDNN
            weights where that is faster (`liam_hf.packed_linear`: a CPU, fp32, one frame or so at a time).
            The features equal the plain tower's up to float rounding; it keeps a packed copy of the tower's
            weights (about 350 MB for ViT-B-32). False: the plain tower, bit for bit as in training.
    """

    def __init__(
        self,
        model: LiamForActionPrediction,
        processor: Any,
        *,
        do_sample: bool = False,
        temperature: float = 1.0,
        seed: int | None = None,
        pack_image_tower: bool = True,
    ) -> None:
        if do_sample and not temperature > 0:
            raise ValueError(f"temperature must be > 0 to sample; got {temperature}")
        if hasattr(processor, "check_config"):
            processor.check_config(model.config)
        self.model = model
        self.processor = processor
        self.do_sample = do_sample
        self.temperature = temperature
        self._generator = torch.Generator().manual_seed(seed) if seed is not None else None
        self.episodes: LiamEpisodes | None = None
        self._packed = PackedLinears() if pack_image_tower and packing_available() else None

    @property
    def device(self) -> torch.device:
        """The device of the model's parameters, where the agent's inputs go."""
        return next(self.model.parameters()).device

    @property
    def step(self) -> int:
        """Number of steps taken since `reset` / `reset_batch`."""
        return 0 if self.episodes is None else self.episodes.num_steps

    @property
    def batch_size(self) -> int:
        """Episodes currently in the batch."""
        return 0 if self.episodes is None else self.episodes.batch_size

    def steps_left(self) -> list[int]:
        """Steps each episode of the batch can still take within the model's max_position_embeddings."""
        if self.episodes is None:
            raise RuntimeError("call reset(instruction) or reset_batch(instructions) first")
        return [int(n) for n in self.episodes.steps_left()]

    def reset(self, instruction: str | list[str]) -> None:
        """Start one episode: tokenise and encode the instruction (goal first, then step sentences) once."""
        self.reset_batch([instruction])

    def reset_batch(self, instructions: Sequence[str | list[str]]) -> None:
        """Start B episodes at once (one instruction each); they advance in lockstep."""
        if isinstance(instructions, str) or not instructions:
            raise ValueError("reset_batch needs a non-empty list of instructions, one per episode")
        batch = self.processor(instructions=list(instructions), return_tensors="pt")
        inputs = {"input_ids": batch["input_ids"].to(self.device)}
        if "text_attention_mask" in batch:
            inputs["text_attention_mask"] = batch["text_attention_mask"].to(self.device)
        self.episodes = self.model.start_episode(**inputs)

    def keep(self, positions: Sequence[int]) -> None:
        """Keep only the episodes at `positions` of the current batch (in that order).

        Finished episodes dropped this way cost nothing in later steps.
        """
        if self.episodes is None:
            raise RuntimeError("call reset_batch(instructions) before keep()")
        self.episodes.keep(list(positions))

    def _where(self, what: str, index: int) -> str:
        suffix = f" (episode {index} of the batch)" if self.batch_size > 1 else ""
        return f"{what} of step {self.step}{suffix}"

    def _frame_inputs(self, frames: Sequence[Any]) -> dict[str, torch.Tensor]:
        config = self.model.config
        if not config.use_images:
            if any(f is not None for f in frames):
                raise ValueError("this model has use_images=False; call act(frame=None, ...)")
            return {}
        size = config.image_size
        pixels = []
        for i, frame in enumerate(frames):
            if frame is None:
                raise ValueError(
                    "act() needs the current frame (a PIL image or an HxWx3 uint8 array): "
                    f"{self._where('frame', i)}"
                )
            if (
                isinstance(frame, torch.Tensor)
                and frame.dtype.is_floating_point
                and tuple(frame.shape) == (3, size, size)
            ):
                pixels.append(frame)  # already CLIP-preprocessed
            else:
                pixels.append(self.processor.preprocess_images([frame], where=self._where("frame", i))[0])
        pixel_values = torch.stack(pixels).to(self.device)
        if self._packed is None:
            return {"pixel_values": pixel_values}
        with torch.no_grad(), eval_mode(self.model):
            return {"image_embeds": self._packed.image_features(self.model, pixel_values)}

    def _map_inputs(self, semantic_maps: Sequence[Any]) -> dict[str, torch.Tensor]:
        config = self.model.config
        if not config.use_map:
            if any(m is not None for m in semantic_maps):
                raise ValueError("this model has use_map=False; call act(..., semantic_map=None)")
            return {}
        pooled = []
        for i, semantic_map in enumerate(semantic_maps):
            where = self._where("semantic map", i)
            if semantic_map is None:
                raise ValueError(f"act() needs the {where} (C, H, W) (use_map=True)")
            if isinstance(semantic_map, torch.Tensor):
                semantic_map = semantic_map.detach().cpu().numpy()
            semantic_map = np.asarray(semantic_map)
            if semantic_map.ndim != 3:
                raise ValueError(f"{where} must have shape (C, H, W); got {tuple(semantic_map.shape)}")
            pooled.append(self.processor.preprocess_maps(semantic_map[None], where=where)[0])
        return {"maps": torch.stack(pooled).to(self.device)}

    def _previous_ids(self, previous_actions: Sequence[str | int | None] | None) -> torch.Tensor | None:
        if previous_actions is None or all(a is None for a in previous_actions):
            return None
        if self.step == 0:
            raise ValueError("previous_action was given at step 0, where there is no previous action")
        ids = []
        for i, action in enumerate(previous_actions):
            where = self._where("previous_action", i)
            if action is None:
                raise ValueError(f"{where} is None: give every episode's previous action, or none")
            if isinstance(action, str):
                ids.append(self.processor.encode_actions([action], where)[0])
            elif not 0 <= int(action) < self.model.config.num_real_actions:
                raise ValueError(
                    f"{where} must be an action id in [0, {self.model.config.num_real_actions}); got "
                    f"{int(action)}"
                )
            else:
                ids.append(int(action))
        return torch.tensor(ids, dtype=torch.long)

    def act(
        self, frame: Any = None, semantic_map: Any = None, previous_action: str | int | None = None
    ) -> AgentStep:
        """Choose the action of the next step of a single episode (see `act_batch`)."""
        if self.episodes is not None and self.batch_size != 1:
            raise ValueError(f"act() runs one episode; the batch holds {self.batch_size}: use act_batch()")
        return self.act_batch([frame], [semantic_map], [previous_action])[0]

    def act_batch(
        self,
        frames: Sequence[Any] | None = None,
        semantic_maps: Sequence[Any] | None = None,
        previous_actions: Sequence[str | int | None] | None = None,
    ) -> list[AgentStep]:
        """Choose the next action of every episode of the batch (one entry per episode, in batch order).

        Args: frames: the current egocentric frames (PIL image, HxWx3 uint8 array, or a CLIP-preprocessed (3,
            S, S) tensor); None when the model has use_images=False. semantic_maps: the maps of this step, (C,
            H, W) with H, W multiples of 60; None when use_map=False. previous_actions: a_{t-1} (names or ids)
            to feed instead of the agent's own previous predictions (teacher forcing); must be None at the
            first step.
        """
        if self.episodes is None:
            raise RuntimeError("call reset(instruction) before act()")
        batch = self.batch_size
        frames = [None] * batch if frames is None else list(frames)
        semantic_maps = [None] * batch if semantic_maps is None else list(semantic_maps)
        for name, values in (("frames", frames), ("semantic_maps", semantic_maps)):
            if len(values) != batch:
                raise ValueError(f"{name} has {len(values)} entries but the batch holds {batch} episodes")
        if previous_actions is not None and len(previous_actions) != batch:
            raise ValueError(f"previous_actions has {len(previous_actions)} entries; the batch holds {batch}")
        inputs = {**self._frame_inputs(frames), **self._map_inputs(semantic_maps)}
        t = self.step
        out = self.model.step(
            self.episodes,
            previous_action_ids=self._previous_ids(previous_actions),
            do_sample=self.do_sample,
            temperature=self.temperature,
            generator=self._generator,
            **inputs,
        )
        logits, config = out.action_logits.cpu(), self.model.config
        return [
            AgentStep(
                action=config.action_names[int(out.action_ids[i])],
                action_id=int(out.action_ids[i]),
                action_logits=logits[i],
                object=config.object_names[int(out.object_ids[i])],
                progress=float(out.progress[i]),
                step=t,
            )
            for i in range(batch)
        ]
