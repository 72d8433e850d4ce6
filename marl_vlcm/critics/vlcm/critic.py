"""``critic=vlcm``: a pretrained MA-VLCM as MAPPO's centralized critic, served in-process.

Per collected batch (:meth:`VlcmCritic.estimate_values`, once, no gradient):

1. the batch's states are laid out per env as episodes (cut at resets): every root state, plus the
   ``next`` state where an episode ends or the batch does (terminal / bootstrap states);
2. every state's BEV frame goes through the vision tower once (the frame cache);
3. each episode is tiled into windows of ``H`` consecutive states (the last one shorter); one causal
   forward of a window gives the value of each of its states, seen with the window's past only (between
   1 and ``H`` steps of context: the value the pretrained critic learned for every step of a causal clip);
4. windows are batched, and the values land in ``("agents", "state_value")`` (root and ``next``).

Windows never cross an episode boundary, and no state sees a later one. Node features carry the
previous action (zero at an episode start), as in the ``previous``-action clips the critic is trained on,
and the steps left before the env's time limit (from TorchRL's ``step_count``).
What the loss computes per mode (``critic.mode``, see :class:`VlcmCriticConfig`):

- ``frozen``: it reads these values back.
- ``head``: the valuation pass also keeps each state's head features ``[Phi, h]``; the loss runs the value
  head on them, with gradient, and the interval head's pinball loss against the value targets
  (:meth:`VlcmCritic.auxiliary_loss`).
- ``lora``: the loss recomputes the windows of its minibatch with gradient (visual tokens stay cached,
  without gradient), and MAPPO's minibatches are made of whole windows (:meth:`VlcmCritic.minibatch_groups`),
  so an epoch computes each window once. With a frozen graph (``critic.train_graph=false``) the valuation
  pass keeps each window's hidden states entering the first LM layer with adapters (layer ``L - K`` for
  ``critic.lora_layers=K``), and the loss recomputes only the layers from there and the heads. With a
  recurrent actor, whose minibatches are chunks of ``algorithm.chunk_length`` steps
  (:meth:`VlcmCritic.set_sequence_chunks`), windows are also cut at the edges of blocks of whole chunks,
  and minibatches take whole blocks, so no window is computed twice in an epoch.

Scale: the VLCM predicts discounted returns of the team reward on the dataset's scale, which is the
scale of MAPPO's value targets when MAPPO trains on the same team reward and discount, without value
normalisation; :meth:`check_algorithm` refuses a different discount or PopArt normalisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase

from marl_vlcm.critics.base import Critic
from marl_vlcm.critics.checkpoint import check_mappo_checkpoint
from marl_vlcm.critics.vlcm.config import model_config
from marl_vlcm.critics.vlcm.losses import pinball_loss
from marl_vlcm.critics.vlcm.model import QUANTILES, VisionLanguageCritic, checkpoint_tokenizer, load_weights
from marl_vlcm.keys import ACTION, DONE, OBSERVATION, STATE_VALUE, VALUE_TARGET

WINDOW, POSITION, CACHED = ("vlcm", "window"), ("vlcm", "position"), ("vlcm", "value")
FEATURES, BLOCK = ("vlcm", "features"), ("vlcm", "block")  # ``head`` mode's per-state features; chunk blocks
# the per-step entries of a window batch (``[W, H, ...]``), cut together after a batch's longest window
STEP_KEYS = ("obs", "actions", "adjacency", "valid", "time_left", "frame_tokens")


@dataclass
class Layout:
    """Where the states of a ``[E, T]`` batch go (:meth:`VlcmCritic._layout`); ``S`` states in all.

    Attributes:
        source: ``[S]`` 0 for a root state, 1 for a ``next`` state (only where an episode ends).
        step: ``[S]`` the flattened ``e * T + t`` of the batch entry the state comes from.
        position_in_episode: ``[S]`` its index within its episode.
        window_of / position_of: ``[S]`` its window and slot in that window.
        root_index / next_index: ``[E, T]`` the state of each entry's root and ``next``.
        end: ``[E, T]`` where an episode ends (done, or the batch's last step).
        windows: number of windows.
    """

    source: torch.Tensor
    step: torch.Tensor
    position_in_episode: torch.Tensor
    window_of: torch.Tensor
    position_of: torch.Tensor
    root_index: torch.Tensor
    next_index: torch.Tensor
    end: torch.Tensor
    windows: int


def _tuple(key) -> tuple:
    return key if isinstance(key, tuple) else (key,)


class VlcmCritic(Critic):
    """The MA-VLCM behind the critic contract (see the module docstring)."""

    def __init__(self, cfg, world) -> None:
        super().__init__()
        self.cfg, self.world = cfg, world
        model_cfg, self.horizon, self.gamma = cfg.model, cfg.horizon, None
        self.constant_prompt: str | None = None
        if cfg.checkpoint is not None:
            card = check_mappo_checkpoint(cfg.checkpoint)
            model_cfg = model_config(card)
            self.horizon, self.gamma = card["horizon"], card["gamma"]
            self.constant_prompt = card.get("constant_prompt")  # pretrained with the language removed
        lora = cfg.mode == "lora"
        if cfg.checkpoint is None or (lora and model_cfg.adapters != "lora"):
            # no checkpoint, or one without adapters tuned by MAPPO: fresh adapters where ``lora_layers`` puts them
            model_cfg.adapters = "lora" if lora else "none"
            model_cfg.lora_layers = cfg.lora_layers if lora else None
        # else the checkpoint's own architecture: a LoRA-pretrained VLCM keeps its adapters (frozen below, or
        # merged below the top ``lora_layers``)
        if cfg.backbone:
            model_cfg.backbone = cfg.backbone
        tokenizer = checkpoint_tokenizer(cfg.checkpoint) if cfg.checkpoint is not None else None
        self.model = VisionLanguageCritic(model_cfg, tokenizer=tokenizer, attn_implementation=cfg.attn_implementation)
        if cfg.checkpoint is not None:
            load_weights(self.model, cfg.checkpoint, allow_new_adapters=True)
        depth = self.model.lm_layers
        tuned = cfg.lora_layers or depth
        if lora and not 1 <= tuned <= depth:
            raise ValueError(f"critic.lora_layers={cfg.lora_layers} is invalid: backbone {model_cfg.backbone!r} has "
                             f"{depth} LM layers; valid: 1..{depth}, or null (all)")
        if lora and cfg.train_graph and tuned < depth:
            raise ValueError(f"critic.train_graph=true is invalid with critic.lora_layers={cfg.lora_layers} "
                             f"(of {depth}): the graph's <OBS> embeddings enter the LM's first layer, so a trained "
                             "graph needs every "
                             "layer recomputed with gradient; set critic.train_graph=false, or critic.lora_layers=null")
        if lora and model_cfg.lora_layers is not None and model_cfg.lora_layers < tuned:
            raise ValueError(f"critic.lora_layers={cfg.lora_layers} is invalid with "
                             f"critic.checkpoint={cfg.checkpoint}: its adapters are in the top "
                             f"{model_cfg.lora_layers} LM layers only")
        self.first_tuned_layer = depth - tuned  # the LM layers from here carry trained adapters (``lora``)
        self.trains_graph = cfg.trains_graph
        if cfg.mode in ("frozen", "head"):
            self.model.requires_grad_(False)
            self._merge_adapters()
            if cfg.mode == "head":
                self.model.value_head.requires_grad_(True)
                self.model.interval_head.requires_grad_(True)
        else:
            if cfg.lora_layers is not None:
                self._merge_adapters(below=self.first_tuned_layer)
            if not self.trains_graph:
                for part in (self.model.graph, self.model.obs_proj, self.model.visual_adapter, self.model.text_proj,
                             self.model.film, self.model.film_obs):
                    if part is not None:
                        part.requires_grad_(False)
                self.model.obs_token.requires_grad_(False)
                self.model.time_embedding.requires_grad_(False)
        # the loss recomputes layers ``first_tuned_layer..`` from hidden states kept by the valuation pass
        self.layer_cache = lora and cfg.layer_cache and not self.trains_graph
        self.model.eval()
        if world.time_limit is None or world.prompt is None:
            raise ValueError(f"critic=vlcm needs the world's time limit and prompts; env={world.name!r} declares "
                             f"time_limit={world.time_limit}, prompt={'set' if world.prompt else None} "
                             "(use a marl-vlcm world)")
        self.time_limit = world.time_limit
        # what ``forward`` reads (the loss's minibatches carry only these: no frames gathered every epoch);
        # ``estimate_values`` reads OBSERVATION, ACTION, "frame", "adjacency", "world_seed", "step_count", done
        self.in_keys = [CACHED, FEATURES] if cfg.mode == "head" else [WINDOW, POSITION, CACHED]
        # MAPPO checkpoints hold the critic's trainable tensors only: the frozen backbone weights come from the
        # backbone's source again (a real one has 0.9-7B of them)
        self._frozen = {f"model.backbone.{n}" for n, p in self.model.backbone.named_parameters(remove_duplicate=False)
                        if not p.requires_grad}
        self._frozen |= {f"model.backbone.{n}" for n, _ in self.model.backbone.named_buffers()  # pretrained parts'
                         if n.startswith(("vision_part.", "text_part."))}  # batch-norm statistics and the like
        self._register_state_dict_hook(VlcmCritic._drop_frozen)
        self.register_load_state_dict_post_hook(VlcmCritic._allow_missing_frozen)
        self._block: int | None = None  # steps per block of whole chunks (``set_sequence_chunks``), lora mode
        self._layers: dict[str, torch.Tensor] = {}  # per window: hidden states entering ``first_tuned_layer``, h
        self._windows: TensorDict | None = None

    def _merge_adapters(self, below: int | None = None) -> None:
        """Fold LoRA adapters that stay fixed into their base weights: equal values (to float error),
        without the adapters' extra matmuls (15% of the valuation time of the tiny backbone). ``below``: only
        those outside LM layers ``below..`` (the vision tower's and the lower LM layers'), which are frozen."""
        import re

        from peft.tuners.lora import LoraLayer

        for name, module in self.model.backbone.named_modules():
            if not isinstance(module, LoraLayer):
                continue
            layer = re.search(r"language_model\.layers\.(\d+)\.", name)
            if below is not None and layer is not None and int(layer.group(1)) >= below:
                continue
            module.merge()
            module.requires_grad_(False)

    @staticmethod
    def _drop_frozen(module, state_dict, prefix, local_metadata) -> None:
        for name in module._frozen:
            state_dict.pop(prefix + name, None)

    @staticmethod
    def _allow_missing_frozen(module, incompatible) -> None:
        frozen = tuple(module._frozen)
        incompatible.missing_keys[:] = [k for k in incompatible.missing_keys if not k.endswith(frozen)]

    # -- the contract ---------------------------------------------------------------------------------
    def check_algorithm(self, algorithm) -> None:
        if algorithm.value_norm:
            raise ValueError("algorithm.value_norm=true is invalid with critic=vlcm: the VLCM predicts returns on "
                             "the dataset's scale, which PopArt normalisation would misread; set "
                             "algorithm.value_norm=false (critic=vlcm sets it unless the command line sets it)")
        if self.gamma is not None and abs(algorithm.gamma - self.gamma) > 1e-9:
            raise ValueError(f"algorithm.gamma={algorithm.gamma} is invalid with "
                             f"critic.checkpoint={self.cfg.checkpoint}:"
                             f" it predicts returns discounted with gamma={self.gamma}")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Values of a minibatch of states valued by :meth:`estimate_values`. With gradient: the value head
        on the kept features (``head``), or the states' windows recomputed (``lora``); otherwise, and in
        ``frozen`` mode, the values read back."""
        if torch.is_grad_enabled() and self.cfg.mode == "head":
            family = self.model.family_index([self.world.name])[0]
            value = self.model.value_from_features(tensordict.get(FEATURES), family)
        elif torch.is_grad_enabled() and self.cfg.mode == "lora":
            value = self._window_values(tensordict.get(WINDOW), tensordict.get(POSITION))
        else:
            value = tensordict.get(CACHED)
        tensordict.set(STATE_VALUE, value[..., None, None].expand(*value.shape, self.world.n_agents, 1))
        return tensordict

    def auxiliary_loss(self, minibatch: TensorDictBase) -> torch.Tensor | None:
        """In ``head`` mode, the interval head's pinball loss on the kept features against MAPPO's value
        targets (in the model's normalised units, as in pretraining), so the head-tuned critic's intervals
        follow its values; ``None`` in the other modes."""
        if self.cfg.mode != "head":
            return None
        family = self.model.family_index([self.world.name])[0]
        raw = torch.sort(self.model.interval_head(minibatch.get(FEATURES)), -1).values
        target = minibatch.get(VALUE_TARGET)[..., 0, 0]
        normalised = (target - self.model.value_shift[family]) / self.model.value_scale[family]
        return pinball_loss(raw.reshape(-1, raw.shape[-1]), normalised.reshape(-1), QUANTILES)

    def minibatch_groups(self, batch: TensorDictBase) -> torch.Tensor | None:
        """In ``lora`` mode, the window of each state (a minibatch recomputes the windows of its states with
        gradient, so whole windows per minibatch compute each window once per epoch), or with
        :meth:`set_sequence_chunks` its block of whole chunks (windows never cross one)."""
        if self.cfg.mode != "lora":
            return None
        return batch.get(BLOCK) if self._block is not None else batch.get(WINDOW)

    def set_sequence_chunks(self, length: int | None) -> None:
        """MAPPO's minibatches are chunks of ``length`` consecutive steps of each env (``None``: single
        states). In ``lora`` mode, windows are then cut at the edges of blocks of whole chunks (the most
        chunks within ``H`` steps, at least one; from the batch's first step), and :meth:`minibatch_groups`
        gives blocks: a chunk lies in one block and so does every window, so each window is recomputed by
        one minibatch of an epoch. Values change only where a block edge cuts an episode's window."""
        if length is not None and length < 1:
            raise ValueError(f"chunk length {length} is invalid; valid: >= 1, or None")
        self._block = None if length is None or self.cfg.mode != "lora" else length * max(1, self.horizon // length)

    @torch.no_grad()
    def estimate_values(self, batch: TensorDictBase) -> TensorDictBase:
        """Values of every root and ``next`` state of a ``[E, T]`` rollout (module docstring)."""
        layout = self._layout(batch)
        windows = self._tile(batch, layout)
        self._layers = {}
        values, features = self._values(windows, keep_features=self.cfg.mode == "head", keep_layers=self.layer_cache)
        per_state = values[layout.window_of, layout.position_of]
        n = self.world.n_agents
        root_value, next_value = per_state[layout.root_index], per_state[layout.next_index]
        batch.set(STATE_VALUE, root_value[..., None, None].expand(*root_value.shape, n, 1).clone())
        batch.set(("next", *STATE_VALUE), next_value[..., None, None].expand(*next_value.shape, n, 1).clone())
        batch.set(CACHED, root_value)
        root_window, root_position = layout.window_of[layout.root_index], layout.position_of[layout.root_index]
        batch.set(WINDOW, root_window)
        batch.set(POSITION, root_position)
        if features is not None:
            batch.set(FEATURES, features[root_window, root_position])
        if self._block is not None:
            envs, steps = batch.batch_size
            blocks = -(-steps // self._block)
            batch.set(BLOCK, torch.arange(envs)[:, None] * blocks + torch.arange(steps)[None] // self._block)
        self._windows = windows
        return batch

    # -- layout ---------------------------------------------------------------------------------------
    def _layout(self, batch: TensorDictBase) -> "Layout":
        """Where every state of a ``[E, T]`` batch goes (:class:`Layout`), in tensor ops.

        States are numbered env by env, step by step: the root state of ``(e, t)``, then its ``next``
        state where an episode ends there (done, or the batch's last step). So the next state of every
        entry is the state numbered after its root: the inserted terminal/bootstrap state at an end, the
        next root state otherwise. Windows tile each episode from its start, and with chunk blocks
        (:meth:`set_sequence_chunks`) each piece of an episode within a block from the piece's start."""
        envs, steps = batch.batch_size
        end = batch.get(("next", DONE)).reshape(envs, steps).clone()
        end[:, -1] = True  # an episode cut by the batch ends there too
        per_step = 1 + end.reshape(-1).long()  # states each (e, t) adds: root, and next at an end
        first = per_step.cumsum(0) - per_step  # state number of each root
        count = int(per_step.sum())
        step_of = torch.repeat_interleave(torch.arange(envs * steps), per_step)  # [S] its (e, t), flattened

        def pieces(starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            """Each state's piece (numbered) and its index within it; ``starts [E, T]``: a piece starts there."""
            piece_of = torch.repeat_interleave(starts.reshape(-1).long().cumsum(0) - 1, per_step)
            length = torch.bincount(piece_of)
            return piece_of, torch.arange(count) - (length.cumsum(0) - length)[piece_of]

        starts = torch.zeros(envs, steps, dtype=torch.bool)
        starts[:, 0] = True
        starts[:, 1:] = end[:, :-1]
        position = pieces(starts)[1]  # index within the episode
        if self._block is not None:
            starts[:, self._block::self._block] = True
        segment_of, in_segment = pieces(starts)
        length = torch.bincount(segment_of)
        per_segment = (length + self.horizon - 1) // self.horizon
        window_of = (per_segment.cumsum(0) - per_segment)[segment_of] + in_segment // self.horizon
        source = torch.arange(count) - first[step_of]  # 0: root, 1: next
        return Layout(source=source, step=step_of, position_in_episode=position, window_of=window_of,
                      position_of=in_segment % self.horizon, root_index=first.reshape(envs, steps),
                      next_index=(first + 1).reshape(envs, steps), end=end, windows=int(per_segment.sum()))

    def _tile(self, batch: TensorDictBase, layout: "Layout") -> TensorDict:
        """Windows ``[W, H]`` of consecutive states of one episode, with their visual tokens (each frame
        through the vision tower once, in batches of ``critic.frame_batch``); steps past a window's end are zero.

        Only what the critic reads is gathered: the root states' frames, and the ``next`` frames at
        episode ends (the other ``next`` frames are the following root frames)."""
        horizon, n, p = self.horizon, self.world.n_agents, self.world.obs_dim
        envs, steps = batch.batch_size
        count, w = len(layout.source), layout.windows
        take = torch.full((w, horizon), count, dtype=torch.long)  # state of each slot; ``count``: none
        take[layout.window_of, layout.position_of] = torch.arange(count)
        valid = take < count
        root, ends = layout.root_index.reshape(-1), layout.next_index[layout.end]
        end_steps = layout.end.reshape(-1).nonzero().squeeze(-1)

        def per_state(key) -> torch.Tensor:
            """``[S + 1, ...]`` the key of every state, and a zero row for the empty slots."""
            value = batch.get(key).reshape(envs * steps, *batch.get(key).shape[2:])
            out = value.new_zeros(count + 1, *value.shape[1:])
            out[root] = value
            out[ends] = batch.get(("next", *_tuple(key))).reshape(envs * steps, *value.shape[1:])[end_steps]
            return out

        actions = self._action_features(batch.get(ACTION)).reshape(envs * steps, n, -1)
        previous = actions.new_zeros(count + 1, n, actions.shape[-1])  # a_{t-1}: the action at the state before
        later = (layout.position_in_episode > 0).nonzero().squeeze(-1)  # states with a state before, in-episode
        previous[later] = actions[layout.step[later - 1]]
        step_count = per_state("step_count")[..., 0].float()
        windows = TensorDict({
            "obs": per_state(OBSERVATION)[take], "actions": previous[take], "adjacency": per_state("adjacency")[take],
            "valid": valid, "time_left": (self.time_limit - step_count).clamp(min=0)[take] * valid,
            "agent_mask": torch.ones(w, n, dtype=torch.bool), "obs_mask": torch.ones(w, n, p, dtype=torch.bool),
            "action_mask": torch.ones(w, actions.shape[-1], dtype=torch.bool)}, batch_size=[w])
        # the root frames as they lie in the batch (a view), then the ``next`` frames at episode ends; their
        # tokens (a sixth of a 64 px frame's bytes at 4 tokens, a quarter at 16) go where the states are
        frames = batch.get("frame")
        roots = frames.reshape(envs * steps, *frames.shape[2:])
        tokens = self._frame_tokens(roots)
        everyone = tokens.new_zeros(count + 1, *tokens.shape[1:])
        everyone[root] = tokens
        everyone[ends] = self._frame_tokens(batch.get(("next", "frame")).reshape(roots.shape)[end_steps])
        windows["frame_tokens"] = everyone[take]
        seeds = per_state("world_seed")[take[:, 0], 0].tolist()  # each window's episode
        windows["prompt"] = NonTensorStack.from_list([self.prompt(int(s)) for s in seeds])
        windows["world"] = NonTensorStack.from_list([self.world.name] * w)
        windows["layout"] = NonTensorStack.from_list([self.world.layout] * w)
        return windows

    def _frame_tokens(self, frames: torch.Tensor) -> torch.Tensor:
        """``[N, r, r, 3]`` uint8 frames -> ``[N, k, c]`` visual features, ``critic.frame_batch`` at a time (a
        rollout's frames are new: not kept in the model's feature cache)."""
        size = self.cfg.frame_batch
        return torch.cat([self.model.visual_features(frames[i:i + size].movedim(-1, -3), cache=False)
                          for i in range(0, len(frames), size)])

    def _action_features(self, actions: torch.Tensor) -> torch.Tensor:
        if self.world.discrete:
            return torch.nn.functional.one_hot(actions.long(), self.world.action_dim).float()
        return actions.float()

    def _window_values(self, window: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        """Values (with gradient) of states given by (window, position): each needed window once, from the
        kept hidden states when :attr:`layer_cache` (layers ``first_tuned_layer..`` only), else in full."""
        if self._windows is None:
            raise RuntimeError("critic=vlcm: forward before estimate_values on the batch")
        unique, inverse = torch.unique(window, return_inverse=True)
        values = self._values_from_kept(unique) if self.layer_cache else self._values(self._windows[unique])[0]
        return values[inverse, position]

    def _values_from_kept(self, rows: torch.Tensor) -> torch.Tensor:
        """``[len(rows), H]`` values of windows ``rows`` from their kept hidden states (:meth:`_keep`): LM
        layers ``first_tuned_layer..`` and the heads only, in batches of ``window_batch`` windows, longest
        first, each cut after its longest window's last state. Windows of several prompt lengths share a
        batch, their prompts left-padded (masked out): fewer, larger calls than one per prompt length."""
        chosen = rows.tolist()  # only what is read, not a gather of the windows' tensors
        prompts, all_worlds = self._windows.get_non_tensor("prompt"), self._windows.get_non_tensor("world")
        lengths = torch.tensor([self.model.prompt_length(prompts[j]) for j in chosen])
        worlds = [all_worlds[j] for j in chosen]
        steps = self._windows["valid"][rows].sum(1)
        per_step = self._windows["frame_tokens"].shape[2] + 1
        values = torch.zeros(len(rows), self.horizon, device=self.model.value_shift.device)
        for batch in torch.argsort(self.horizon - steps, stable=True).split(self.cfg.window_batch):
            cut, longest = int(steps[batch].max()), int(lengths[batch].max())
            padding = longest - lengths[batch]
            source = torch.arange(longest + cut * per_step)[None] - padding[:, None]  # [B, S]: each row's token
            hidden = self._layers["hidden"][rows[batch, None], source.clamp(min=0)] * (source >= 0)[..., None]
            out = self.model.forward_from_layer(hidden, self._layers["h"][rows[batch], :cut],
                                                [worlds[j] for j in batch.tolist()], longest, self.first_tuned_layer,
                                                padding.to(hidden.device))
            values[batch, :cut] = out["value"]
        return values

    def _values(self, windows: TensorDict, keep_features: bool = False,
                keep_layers: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``[W, H]`` values of windows (zero past a window's last state), in batches of at most
        ``window_batch`` windows whose prompts have one length (a batch without padding runs attention on
        SDPA's causal kernel, without a mask), longest windows first, each batch cut after its longest
        window's last state: in a causal model no state attends to the steps after it, so a short
        window (an episode's last) costs its own length, not ``H``.

        ``keep_features``: also return the heads' features ``[W, H, width + gat_hidden]`` (``[Phi, h]``).
        ``keep_layers``: keep in :attr:`_layers` each window's hidden states entering LM layer
        ``first_tuned_layer`` and its ``h`` (:meth:`_values_from_kept` starts from them)."""
        lengths = torch.tensor([self.model.prompt_length(p) for p in windows.get_non_tensor("prompt")])
        steps = windows["valid"].sum(1)
        order = torch.argsort(lengths * (self.horizon + 1) + (self.horizon - steps), stable=True)
        device = self.model.value_shift.device
        count = windows.batch_size[0]
        values = torch.zeros(count, self.horizon, device=device)
        features = None
        for length in torch.unique(lengths):
            group = order[lengths[order] == length]
            for i in range(0, len(group), self.cfg.window_batch):
                index = group[i:i + self.cfg.window_batch]
                cut = int(steps[index].max())
                chosen = windows[index]
                if cut < self.horizon:
                    for key in STEP_KEYS:
                        chosen[key] = chosen[key][:, :cut]
                out, kept = self.model.forward_keeping(chosen, frame_tokens=chosen["frame_tokens"],
                                                       keep_layer=self.first_tuned_layer if keep_layers else None)
                if keep_layers:
                    self._keep(index, kept, out["h"], count, int(lengths.max()), windows["frame_tokens"].shape[2])
                values[index, :cut] = out["value"]
                if keep_features:
                    if features is None:
                        width = out["embedding"].shape[-1] + out["h"].shape[-1]
                        features = torch.zeros(count, self.horizon, width, device=device)
                    features[index, :cut] = torch.cat([out["embedding"], out["h"].float()], -1)
        return values, features

    def _keep(self, index: torch.Tensor, hidden: torch.Tensor, h: torch.Tensor, count: int, longest_prompt: int,
              tokens_per_frame: int) -> None:
        """Keep windows ``index``'s hidden states ``[B, S, width]`` (from their first token) and ``h``."""
        if not self._layers:
            total = longest_prompt + self.horizon * (tokens_per_frame + 1)
            self._layers = {"hidden": hidden.new_zeros(count, total, hidden.shape[-1]),
                            "h": h.new_zeros(count, self.horizon, h.shape[-1])}
        self._layers["hidden"][index, :hidden.shape[1]] = hidden
        self._layers["h"][index, :h.shape[1]] = h

    def prompt(self, seed: int) -> str:
        """The world's prompt for the episode seeded ``seed``, as the env layer declares it (the checkpoint's
        one constant prompt where it was pretrained with ``data.clip.constant_prompt``)."""
        if self.constant_prompt is not None:
            return self.constant_prompt
        return self.world.prompt(seed)

    def naive_values(self, batch: TensorDictBase, which: str = "root") -> torch.Tensor:
        """Reference ``[E, T]`` values of the root (or ``next``) states, each from its own forward on its
        own context, built straight from the batch state by state (frames through the vision tower every
        time): what :meth:`estimate_values` computes in one pass, written the plain way to check it."""
        if which not in ("root", "next"):
            raise ValueError(f"which={which!r} is invalid; valid: root, next")
        out = torch.empty(batch.batch_size)
        for episode in self._episodes(batch):
            for k, (source, e, t) in enumerate(episode):
                if source == 0:  # a root state; its next state is the one after it in the episode
                    out[e, t] = self._naive_value(batch, episode, k if which == "root" else k + 1)
        return out

    def _naive_value(self, batch: TensorDictBase, episode: list[tuple[int, int, int]], k: int) -> torch.Tensor:
        """The value of state ``k`` of ``episode`` seen with its window's past: states ``start..k``."""
        start = k - k % self.horizon  # the first state of its window
        context = episode[start:k + 1]
        n, p = self.world.n_agents, self.world.obs_dim
        actions = self._action_features(batch.get(ACTION))

        def entry(key, state):
            source, e, t = state
            return (batch if source == 0 else batch["next"]).get(key)[e, t]

        previous = [actions[episode[j - 1][1], episode[j - 1][2]] if j > 0 else actions.new_zeros(actions.shape[-2:])
                    for j in range(start, k + 1)]  # a_{t-1}: the action taken at the state before
        step_count = torch.stack([entry("step_count", s)[0] for s in context]).float()
        clip = TensorDict({
            "obs": torch.stack([entry(OBSERVATION, s) for s in context])[None],
            "actions": torch.stack(previous)[None],
            "adjacency": torch.stack([entry("adjacency", s) for s in context])[None],
            "valid": torch.ones(1, len(context), dtype=torch.bool),
            "time_left": (self.time_limit - step_count).clamp(min=0)[None],
            "agent_mask": torch.ones(1, n, dtype=torch.bool), "obs_mask": torch.ones(1, n, p, dtype=torch.bool),
            "action_mask": torch.ones(1, actions.shape[-1], dtype=torch.bool)}, batch_size=[1])
        clip["prompt"] = NonTensorStack.from_list([self.prompt(int(entry("world_seed", episode[start])[0]))])
        clip["world"] = NonTensorStack.from_list([self.world.name])
        clip["layout"] = NonTensorStack.from_list([self.world.layout])
        frames = torch.stack([entry("frame", s) for s in context]).movedim(-1, -3)[None]
        return self.model(clip, frame_tokens=self.model.frame_tokens(frames))["value"][0, -1]

    @staticmethod
    def _episodes(batch: TensorDictBase) -> list[list[tuple[int, int, int]]]:
        """Episodes of states ``(source, env, t)`` (source 0: root, 1: next), cut at resets, the plain way."""
        envs, steps = batch.batch_size
        done = batch.get(("next", DONE)).reshape(envs, steps).tolist()
        episodes: list[list[tuple[int, int, int]]] = []
        for e in range(envs):
            episode: list[tuple[int, int, int]] = []
            for t in range(steps):
                episode.append((0, e, t))
                if done[e][t] or t == steps - 1:  # the episode's last state (terminal, truncated or cut)
                    episode.append((1, e, t))
                    episodes.append(episode)
                    episode = []
        return episodes

    def extra_repr(self) -> str:
        return f"mode={self.cfg.mode}, horizon={self.horizon}, checkpoint={self.cfg.checkpoint}"
