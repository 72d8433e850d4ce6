"""The MA-VLCM's graph inputs: per-agent own features and per-edge relative features, the same columns for
any team size, and equivariant to a permutation of the agents."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import NonTensorStack, TensorDict

from marl_vlcm.critics.vlcm.model import (
    GraphEncoder,
    VisionLanguageCritic,
    VlcmModelConfig,
    graph_features,
    world_layout,
)
from marl_vlcm.envs import make
from marl_vlcm.envs.offroad.config import PER_OTHER_FEATURES
from marl_vlcm.envs.registry import observation_layout

SMALL = {"gat_hidden": 32, "gat_heads": 2}
STEPS = 24


def rollout(name: str, steps: int = STEPS, seed: int = 0, **overrides) -> dict[str, torch.Tensor]:
    """``obs [T, n, p]``, one-hot or continuous ``actions [T, n, a]`` and ``adjacency [T, n, n]`` of a
    random-action episode of world ``name`` (the observation each action was taken at)."""
    small_map = {"map_size": 24} if name.startswith("offroad") else {}
    env = make(name, max_steps=steps + 1, resolution=64, **{**small_map, **overrides})
    obs, _ = env.reset(seed=seed)
    for i, agent in enumerate(env.possible_agents):
        env.action_space(agent).seed(seed + i)
    observations, actions, adjacency = [], [], []
    for _ in range(steps):
        act = {a: env.action_space(a).sample() for a in env.agents}
        observations.append(np.stack([obs[a] for a in env.possible_agents]))
        adjacency.append(env.adjacency())
        if env.config.__class__.__name__ == "RwareConfig":
            actions.append(np.eye(5, dtype=np.float32)[[int(act[a]) for a in env.possible_agents]])
        else:
            actions.append(np.stack([np.asarray(act[a], np.float32) for a in env.possible_agents]))
        obs, *_ = env.step(act)
    return {"obs": torch.from_numpy(np.stack(observations)), "actions": torch.from_numpy(np.stack(actions)),
            "adjacency": torch.from_numpy(np.stack(adjacency))}


def graph_input_columns(graph: GraphEncoder, name: str, episodes: int = 1, steps: int = STEPS
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """Every node row ``[N, node_width]`` and edge row ``[E, edge_width]`` the graph reads of ``episodes``
    random-action episodes of ``steps`` steps of world ``name``."""
    nodes, edges = [], []
    for seed in range(episodes):
        run = rollout(name, steps, seed)
        mask = torch.ones(1, steps, run["obs"].shape[1], dtype=torch.bool)
        inputs = graph.inputs(run["obs"][None], run["actions"][None], run["adjacency"][None], mask,
                              [name.split("-")[0]], [world_layout(name)], torch.arange(steps, 0, -1.0)[None])
        nodes.append(inputs.nodes[inputs.agent_mask])
        edges.append(inputs.edges[inputs.edge_mask])
    return torch.cat(nodes), torch.cat(edges)


def new_columns(train: torch.Tensor, test: torch.Tensor) -> list[int]:
    """Columns constant in ``train`` that vary in ``test`` (inputs that never varied in training)."""
    constant = (train == train[:1]).all(0)
    return torch.nonzero(constant & ~(test == train[:1]).all(0)).flatten().tolist()


def slot_layout(obs: torch.Tensor, n_agents: int) -> torch.Tensor:
    """The observation with the other robots' slots moved last (the graph inputs before format 3)."""
    own, slots = 13, PER_OTHER_FEATURES * (n_agents - 1)
    return torch.cat([obs[..., :own], obs[..., own + slots:], obs[..., own:own + slots]], -1)


@pytest.mark.parametrize(("small", "large"), [
    ("offroad-3ag", "offroad-5ag"),
    # rware's sensor window shows a neighbour (with its heading) in a given cell rarely in a 2-agent team: 8,000
    # steps see every cell so (in ~30 s)
    pytest.param("rware-tiny-2ag", "rware-tiny-4ag", marks=pytest.mark.slow)])
def test_a_larger_team_uses_no_input_column_that_was_constant_in_training(small: str, large: str) -> None:
    """The graph inputs of the larger team vary only in columns that varied in the smaller team's data;
    the other agents' observation slots (the check's control) would put the extra robots into columns that
    were always zero for the smaller team."""
    graph = GraphEncoder(VlcmModelConfig(**SMALL))
    train_nodes, train_edges = graph_input_columns(graph, small,
                                                   *((16, 500) if small.startswith("rware") else (2, STEPS)))
    test_nodes, test_edges = graph_input_columns(graph, large)
    assert train_nodes.shape[-1] == test_nodes.shape[-1] and train_edges.shape[-1] == test_edges.shape[-1]
    assert new_columns(train_nodes, test_nodes) == [] and new_columns(train_edges, test_edges) == []
    assert (~(train_edges == train_edges[:1]).all(0)).sum() == world_layout(small).edge_width  # edges carry data
    if small.startswith("offroad"):  # control: the same check on the slot inputs finds the 5-robot slots
        slot_train = slot_layout(rollout(small)["obs"], 3).flatten(0, 1)
        slot_test = slot_layout(rollout(large)["obs"], 5).flatten(0, 1)
        width = slot_test.shape[-1]
        found = new_columns(torch.nn.functional.pad(slot_train, (0, width - slot_train.shape[-1])), slot_test)
        assert found == list(range(slot_train.shape[-1], width))


def test_rware_observation_is_the_same_width_for_any_team() -> None:
    """rware's flattened observation is 8 own features and a fixed sensor window (7 per cell, the agents
    in it included): its width depends on the sensor range, not on the team size."""
    widths = {name: rollout(name, steps=1)["obs"].shape[-1] for name in ("rware-tiny-2ag", "rware-tiny-4ag")}
    assert set(widths.values()) == {8 + 9 * 7}
    assert rollout("rware-tiny-2ag", steps=1, sensor_range=2)["obs"].shape[-1] == 8 + 25 * 7


def test_offroad_edge_features_are_the_relative_quantities_the_world_observes() -> None:
    """The edge ``(i, j)`` holds robot ``j`` seen from robot ``i``: the offset and relative velocity in
    ``i``'s frame that the world writes into ``i``'s slot of ``j`` (computed here from own features only)."""
    run = rollout("offroad-3ag")
    obs, n = run["obs"], 3
    _, edges = graph_features(obs, world_layout("offroad-3ag"), n)
    for i in range(n):
        for k in range(n - 1):
            j = (i + k + 1) % n  # the world lists the others from i + 1 on, cyclically
            slot = obs[:, i, 13 + 4 * k:13 + 4 * (k + 1)]
            torch.testing.assert_close(edges[:, i, j, :2], slot[:, :2], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(edges[:, i, j, 2], slot[:, :2].norm(dim=-1), atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(edges[:, i, j, 5:7] / 2, slot[:, 2:4], atol=1e-5, rtol=1e-5)
    assert edges[:, :, :, 5:].abs().sum() > 0  # robots moved
    torch.testing.assert_close(edges[:, range(n), range(n)], torch.tensor([0, 0, 0, 1, 0, 0, 0.0]).expand(STEPS, n, 7))


def hand_made_clip(run: dict[str, torch.Tensor], world: str, pad_agents: int = 0) -> TensorDict:
    """A one-clip batch of a rollout (random frames), with ``pad_agents`` masked padding agents appended."""
    obs, actions, adjacency = run["obs"][None], run["actions"][None], run["adjacency"][None]
    n = obs.shape[2]
    obs = torch.nn.functional.pad(obs, (0, 0, 0, pad_agents))
    actions = torch.nn.functional.pad(actions, (0, 0, 0, pad_agents))
    adjacency = torch.nn.functional.pad(adjacency, (0, pad_agents, 0, pad_agents))
    agent_mask = torch.arange(n + pad_agents)[None] < n
    steps = obs.shape[1]
    generator = torch.Generator().manual_seed(0)
    clip = TensorDict({"obs": obs, "actions": actions, "adjacency": adjacency, "agent_mask": agent_mask,
                       "obs_mask": agent_mask[..., None].expand(1, n + pad_agents, obs.shape[-1]).clone(),
                       "action_mask": torch.ones(1, actions.shape[-1], dtype=torch.bool),
                       "valid": torch.ones(1, steps, dtype=torch.bool),
                       "time_left": torch.arange(steps, 0, -1.0)[None],
                       "frames": torch.randint(0, 256, (1, steps, 3, 32, 32), dtype=torch.uint8, generator=generator)},
                      batch_size=[1])
    clip["prompt"] = NonTensorStack.from_list(["Three Jackal robots must each drive to their own goal."])
    clip["world"] = NonTensorStack.from_list([world])
    clip["layout"] = NonTensorStack.from_list([world_layout(world)])
    return clip


def permuted(clip: TensorDict, perm: torch.Tensor) -> TensorDict:
    out = clip.clone()
    for key in ("obs", "actions"):
        out[key] = clip[key][:, :, perm]
    out["adjacency"] = clip["adjacency"][:, :, perm][:, :, :, perm]
    out["agent_mask"], out["obs_mask"] = clip["agent_mask"][:, perm], clip["obs_mask"][:, perm]
    return out


@pytest.mark.parametrize("world", ["offroad-3ag", "rware-tiny-4ag"])
def test_permuting_the_agents_permutes_only_the_node_order(world: str) -> None:
    """Agents (observations, actions, adjacency, agent mask) permuted, a masked padding agent moved into the
    middle: the team value is unchanged and each agent's node state moves with it."""
    torch.manual_seed(0)
    critic = VisionLanguageCritic(VlcmModelConfig(**SMALL)).eval()
    with torch.no_grad():  # move the graph off its init, so that its parts all carry signal
        for param in critic.graph.parameters():
            param.add_(0.05 * torch.randn_like(param))
    clip = hand_made_clip(rollout(world, steps=8), world, pad_agents=1)
    n = clip["obs"].shape[2]
    perm = torch.tensor([n - 2, n - 1, *range(n - 2)])  # the padding agent (last) lands at index 1
    other = permuted(clip, perm)
    with torch.no_grad():
        values, values_perm = critic(clip)["value"], critic(other)["value"]
        states = critic.graph.node_states(critic.graph_inputs(clip))
        states_perm = critic.graph.node_states(critic.graph_inputs(other))
    torch.testing.assert_close(values_perm, values, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(states_perm, states[:, :, perm], atol=1e-5, rtol=1e-5)
    assert states[:, :, -1].abs().sum() == 0 and states[:, :, :-1].abs().sum() > 0
    # control: the same rows with another agent's observation change the value (the check can fail)
    swapped = clip.clone()
    swapped["obs"][:, :, 0] = clip["obs"][:, :, 1]
    with torch.no_grad():
        assert not torch.allclose(critic(swapped)["value"], values, atol=1e-4)


def test_the_planner_hint_option_narrows_the_offroad_layout() -> None:
    with_hint, without = observation_layout("offroad-3ag"), observation_layout("offroad-3ag", planner_hint=False)
    assert with_hint.own == without.own + 3 and with_hint.edge_width == without.edge_width == 7
    nodes, _ = graph_features(rollout("offroad-3ag", steps=2, planner_hint=False)["obs"], without, 3)
    assert nodes.shape[-1] == without.own + 25


def collect(out, *extra: str):
    from marl_vlcm import cli

    cli.main(["collect", "env=offroad-2ag", f"out_dir={out}", "episodes=2", "+overrides.max_steps=8",
              "+overrides.map_size=24", "episodes_per_shard=2", "pilot_episodes=0",
              "levels=[{name: random, kind: random}, {name: expert}]", *extra])
    return out


def test_pretrain_without_the_planner_hint_records_its_layout_and_refuses_old_checkpoints(tmp_path) -> None:
    """A dataset collected with ``planner_hint=false`` carries its layout to the model, which trains on it,
    records its node columns and refuses clips of the other layout; a checkpoint of format_version 2 (slot
    inputs) is refused with the reason."""
    import json

    from marl_vlcm import cli
    from marl_vlcm.critics import checkpoint as ckpt
    from marl_vlcm.data import ClipConfig, ClipDataset, collate_clips

    unhinted = collect(tmp_path / "unhinted", "+overrides.planner_hint=false")
    hinted = collect(tmp_path / "hinted")
    config = ClipConfig(horizon=4, clips_per_episode=2, shuffle_buffer=0)
    clips = collate_clips(list(ClipDataset(str(unhinted), config)))
    assert {layout.own for layout in clips.get_non_tensor("layout")} == {10}
    run = tmp_path / "run"
    cli.main(["pretrain", f"data.train=[{unhinted}]", f"run_dir={run}", "steps=2", "data.clip.horizon=4",
              "data.clip.clips_per_episode=2", "data.clip.shuffle_buffer=0", "data.workers=0", "batch_size=2",
              "micro_batch=2", "model.gat_hidden=32", "model.gat_heads=2", "logger.wandb=false", "warmup_steps=1",
              "stats_clips=8"])
    critic = VisionLanguageCritic.from_pretrained(run / "checkpoint").eval()
    offroad = critic.cfg.families.index("offroad")
    assert int(critic.graph.node_columns[offroad]) == 10 + 25
    assert critic.graph.edge_scale[offroad, :7].ne(1).any()  # edge statistics were set
    with torch.no_grad():
        assert torch.isfinite(critic(clips)["value"]).all()
        with pytest.raises(ValueError, match="trained on 35.*planner_hint"):
            critic(collate_clips(list(ClipDataset(str(hinted), config))))
    card = json.loads((run / "checkpoint" / ckpt.CONFIG).read_text())
    assert card["format_version"] == ckpt.FORMAT_VERSION == 3
    (run / "checkpoint" / ckpt.CONFIG).write_text(json.dumps({**card, "format_version": 2}))
    with pytest.raises(ckpt.CheckpointVersionError, match="format_version 2.*fixed observation slots.*retrain"):
        VisionLanguageCritic.from_pretrained(run / "checkpoint")
