"""What every LeRobot VLA adapter shares (SmolVLA, π0, π0.5): inputs, language, statistics, loading, attention.

* :func:`gather_inputs` turns an observation ``[*B]`` (a tensordict or a mapping, LeRobot
  feature names or renamed by a ``key_map``) into LeRobot's flat ``[N]`` batch, with the
  shape checks and the ``uint8`` camera frames read as ``[0, 1]``;
* :func:`language_of` reads the instruction: stored tokens, ``"task"`` strings, or a default;
* :func:`affine_from_postprocessor` reads the action normalisation off LeRobot's unnormaliser;
* :func:`load_checkpoint` loads a policy and its saved processors with one offline error;
* :func:`shared_trailing_dims` and :func:`shared_prefix_attention` let ``K`` chunks attend to
  one copy of a cached prefix (stride-0 context views, no ``repeat``).
"""
from __future__ import annotations

import contextlib
import io
import math
from collections.abc import Mapping, Sequence

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from torch import Tensor

from rfd_torchrl import keys

__all__ = ["task_list", "gather_inputs", "language_of", "affine_from_postprocessor", "load_checkpoint",
           "shared_trailing_dims", "base_context", "shared_prefix_attention", "check_key_map"]


def task_list(value, n: int) -> list[str]:
    """``n`` task strings from a string, a list, or tensordict non-tensor data.

    Example:
        >>> task_list("open the drawer", 2)
        ['open the drawer', 'open the drawer']
    """
    if isinstance(value, NonTensorStack):
        value = value.tolist()
    elif isinstance(value, NonTensorData):
        value = value.data
    if isinstance(value, str):
        return [value] * n
    flat: list = []

    def walk(v):
        if isinstance(v, str):
            flat.append(v)
        elif isinstance(v, Sequence):
            for x in v:
                walk(x)
        else:
            raise TypeError(f"task must be strings, got {type(v).__name__}: {v!r}")

    walk(value)
    if len(flat) == 1:
        return flat * n
    if len(flat) != n:
        raise ValueError(f"got {len(flat)} task strings for a batch of {n} observations")
    return flat


def check_key_map(key_map: Mapping | None, input_keys: Sequence[str]) -> dict:
    """``{lerobot_feature: observation_key}`` for every input feature; unknown features are an error.

    Example:
        >>> check_key_map({"observation.state": "obs"}, ["observation.state", "observation.images.image"])
        {'observation.state': 'obs', 'observation.images.image': 'observation.images.image'}
    """
    key_map = dict(key_map or {})
    unknown = sorted(set(key_map) - set(input_keys))
    if unknown:
        raise KeyError(f"key_map names {unknown}, which are not input features of the policy ({list(input_keys)})")
    return {k: key_map.get(k, k) for k in input_keys}


def gather_inputs(observation, key_map: Mapping[str, object], config) -> tuple[dict, torch.Size]:
    """The policy's input features of an observation ``[*B]`` as a flat LeRobot batch ``[N]``, and ``B``.

    ``key_map`` is :func:`check_key_map`'s; ``config`` the LeRobot policy config (its
    ``input_features`` give the expected shapes). ``uint8`` frames become float in ``[0, 1]``.

    Example:
        >>> from types import SimpleNamespace
        >>> cfg = SimpleNamespace(input_features={"observation.state": SimpleNamespace(shape=(3,))})
        >>> batch, shape = gather_inputs({"observation.state": torch.zeros(2, 5, 3)}, {"observation.state": "observation.state"}, cfg)
        >>> batch["observation.state"].shape, shape
        (torch.Size([10, 3]), torch.Size([2, 5]))
    """
    if not isinstance(observation, (TensorDictBase, Mapping)):
        raise TypeError(f"a VLA observation is a TensorDict or a mapping, got {type(observation).__name__}")
    present = observation.keys(True) if isinstance(observation, TensorDictBase) else observation.keys()
    missing = [f"{k!r} (as {v!r})" for k, v in key_map.items() if v not in present]
    if missing:
        raise KeyError(f"observation lacks the policy's input features {missing}; "
                       f"it has {sorted(map(str, observation.keys()))}")
    first_key = next(iter(key_map))
    first = observation[key_map[first_key]]
    nfeat = len(config.input_features[first_key].shape)
    shape = first.shape[: first.ndim - nfeat]
    n = math.prod(shape)
    batch = {}
    for k, src in key_map.items():
        value = observation[src]
        expected = tuple(config.input_features[k].shape)
        if tuple(value.shape[len(shape):]) != expected or value.shape[:len(shape)] != shape:
            raise ValueError(f"observation {src!r} has shape {tuple(value.shape)}, expected {tuple(shape)} + {expected}")
        value = value.reshape(n, *expected)
        if value.dtype == torch.uint8:  # camera frames as stored (0..255): the policy reads [0, 1]
            value = value.to(torch.float32) / 255.0
        batch[k] = value.to(torch.float32)
    return batch, shape


def language_of(observation, n: int, default_task: str | None):
    """``("tokens", tokens, mask)`` if the observation stores tokenised language, else ``("task", [str] * n)``.

    Example:
        >>> language_of({}, 2, "push the cube")
        ('task', ['push the cube', 'push the cube'])
    """
    present = observation.keys()
    if keys.LANG_TOKENS in present:
        return "tokens", observation[keys.LANG_TOKENS].reshape(n, -1), observation[keys.LANG_MASK].reshape(n, -1).bool()
    if "task" in present:
        task = observation.get("task") if isinstance(observation, TensorDictBase) else observation["task"]
    elif default_task is not None:
        task = default_task
    else:
        raise KeyError("observation has no 'task' and no language tokens, and the policy has no default task=")
    return "task", task_list(task, n)


@torch.no_grad()
def affine_from_postprocessor(postprocessor, action_dim: int) -> tuple[Tensor, Tensor]:
    """``loc, scale`` with ``a = scale * x + loc``, read off LeRobot's unnormaliser (exact for every mode).

    Example:
        >>> loc, scale = affine_from_postprocessor(lambda x: 2 * x + 1, 3)
        >>> loc.tolist(), scale.tolist()
        ([1.0, 1.0, 1.0], [2.0, 2.0, 2.0])
    """
    probe = torch.stack([torch.zeros(action_dim), torch.ones(action_dim)])
    out = postprocessor(probe.clone()).to(torch.float32)
    return out[0], out[1] - out[0]


def load_checkpoint(policy_cls, repo_or_dir: str, name: str, *, weights_marker: str | None = None):
    """``(policy, preprocessor, postprocessor)`` saved by LeRobot, with one error for anything missing.

    ``weights_marker``: a line LeRobot prints when it falls back to random weights (π0 / π0.5
    return an untrained model when ``model.safetensors`` is missing); seeing it is an error.

    Example:
        >>> from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
        >>> load_checkpoint(SmolVLAPolicy, "/nonexistent/ckpt", "SmolVLA")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        OSError: could not load SmolVLA '/nonexistent/ckpt' (...). Without network access, download it first ...
    """
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action

    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):  # LeRobot prints what it loads
            policy = policy_cls.from_pretrained(repo_or_dir)
        if weights_marker is not None and weights_marker in printed.getvalue():
            raise OSError(f"no weights found ({printed.getvalue().strip().splitlines()[-2:]})")
        pre = PolicyProcessorPipeline.from_pretrained(repo_or_dir, config_filename="policy_preprocessor.json")
        post = PolicyProcessorPipeline.from_pretrained(
            repo_or_dir, config_filename="policy_postprocessor.json",
            to_transition=policy_action_to_transition, to_output=transition_to_policy_action)
    except (OSError, ValueError) as err:  # missing files, unreachable hub, malformed id
        raise OSError(
            f"could not load {name} {repo_or_dir!r} ({err}). Without network access, download it first "
            f"(`huggingface-cli download {repo_or_dir}`) and pass the local directory, or set HF_HUB_OFFLINE=1 "
            "to use the hub cache"
        ) from err
    return policy, pre, post


def shared_trailing_dims(context: TensorDictBase) -> int:
    """How many trailing batch dimensions every context leaf broadcasts (stride 0 or size 1).

    Example:
        >>> from tensordict import TensorDict
        >>> ctx = TensorDict({"k": torch.randn(2, 3)}, [2]).unsqueeze(-1).expand(2, 4)
        >>> shared_trailing_dims(ctx)
        1
    """
    nd = context.batch_dims
    leaves = list(context.values(include_nested=True, leaves_only=True))
    shared = 0
    for dim in reversed(range(nd)):
        if all(t.shape[dim] == 1 or t.stride(dim) == 0 for t in leaves):
            shared += 1
        else:
            break
    return shared


def base_context(context: TensorDictBase, batch: torch.Size) -> tuple[TensorDictBase, int]:
    """The distinct contexts ``[N]`` under a (possibly expanded) context, and the chunks per context ``S``.

    Example:
        >>> from tensordict import TensorDict
        >>> ctx = TensorDict({"k": torch.randn(2, 3)}, [2]).unsqueeze(-1).expand(2, 4)
        >>> base, group = base_context(ctx, torch.Size([2, 4]))
        >>> base.batch_size, group
        (torch.Size([2]), 4)
    """
    if tuple(context.batch_size) != tuple(batch):
        raise ValueError(f"context batch {tuple(context.batch_size)} does not match chunk batch {tuple(batch)}")
    shared = shared_trailing_dims(context)
    nd = context.batch_dims
    base = context[(slice(None),) * (nd - shared) + (0,) * shared] if shared else context
    return base.reshape(-1), math.prod(batch[nd - shared:])


def shared_prefix_attention(q: Tensor, kp: Tensor, vp: Tensor, valid: Tensor, own_kv, group: int, *,
                            causal: bool) -> Tensor:
    """Softmax attention of ``S`` chunks per prefix to the shared prefix and (optionally) to themselves.

    ``q [N*S, H, heads, hd]``; ``kp, vp [N, kv, L, hd]`` shared by the ``S = group`` chunks of a
    prefix (never copied); ``valid [N, L]``; ``own_kv`` the chunk's own keys/values
    ``[N*S, H, kv, hd]`` or ``None``; ``causal``: own tokens attend causally (SmolVLA) or to
    the whole chunk (π0, π0.5). The softmax runs over prefix and own keys jointly (in
    float32, scale ``hd ** -0.5``), as the models' eager attention; the output is float32.

    Example:
        >>> q, kp = torch.randn(6, 4, 2, 8), torch.randn(2, 1, 5, 8)
        >>> own = (torch.randn(6, 4, 1, 8), torch.randn(6, 4, 1, 8))
        >>> shared_prefix_attention(q, kp, kp, torch.ones(2, 5, dtype=torch.bool), own, 3, causal=False).shape
        torch.Size([6, 4, 16])
    """
    n, kv, L, hd = kp.shape
    H, heads = q.shape[1], q.shape[2]
    g = heads // kv  # grouped-query attention: query head h reads key head h // g
    # [N, kv, S, g*H, hd]: the S chunks' queries against the prefix as one matrix product
    qg = (q.float() * hd ** -0.5).reshape(n, group, H, kv, g, hd).permute(0, 3, 1, 4, 2, 5)
    qg = qg.reshape(n, kv, group, g * H, hd)
    s_prefix = torch.matmul(qg.reshape(n, kv, group * g * H, hd), kp.float().transpose(-1, -2))
    s_prefix = s_prefix.masked_fill_(~valid[:, None, None, :], float("-inf")).view(n, kv, group, g * H, L)
    # the softmax over [prefix, own] keys without concatenating them: one max, exp in place, one sum
    # (the max is a constant of the softmax, so it carries no gradient)
    m = s_prefix.detach().amax(-1, keepdim=True)
    if own_kv is not None:
        k_own, v_own = (t.reshape(n, group, H, kv, hd).permute(0, 3, 1, 2, 4) for t in own_kv)  # [N, kv, S, H, hd]
        s_own = torch.matmul(qg, k_own.float().transpose(-1, -2))  # [N, kv, S, g*H, H]
        if causal:
            mask = torch.ones(H, H, dtype=torch.bool, device=q.device).tril().repeat(g, 1)
            s_own = s_own.masked_fill_(~mask, float("-inf"))
        m = torch.maximum(m, s_own.detach().amax(-1, keepdim=True))
        p_own = s_own.sub_(m).exp_()
    p_prefix = s_prefix.sub_(m).exp_()
    denom = p_prefix.sum(-1, keepdim=True)
    out = torch.matmul(p_prefix.view(n, kv, group * g * H, L), vp.float()).view(n, kv, group, g * H, hd)
    if own_kv is not None:
        denom = denom + p_own.sum(-1, keepdim=True)
        out = out + torch.matmul(p_own, v_own.float())
    out = out / denom
    # back to [N*S, H, heads*hd] with head index kv*g + g'
    out = out.reshape(n, kv, group, g, H, hd).permute(0, 2, 4, 1, 3, 5)
    return out.reshape(n * group, H, heads * hd)
