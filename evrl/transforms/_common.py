"""Helpers shared by the event transforms: input checks, reset masks, sensor sizes, generators."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

# ITU-R BT.601 luma weights.
BT601 = (0.299, 0.587, 0.114)


def luminance(pixels: torch.Tensor, batch_dims: int, key: str = "pixels") -> torch.Tensor:
    """Frames ``[*B, H, W, 3]`` / ``[*B, H, W]`` (uint8, or float in [0, 1]) -> intensity ``[*B, H, W]`` in [0, 1]."""
    nd = pixels.ndim - batch_dims
    if nd not in (2, 3) or (nd == 3 and pixels.shape[-1] != 3):
        raise ValueError(
            f"{key!r} must be [*B, H, W, 3] (RGB) or [*B, H, W] (grayscale) with batch dims {batch_dims}, "
            f"got shape {tuple(pixels.shape)}."
        )
    if pixels.dtype == torch.uint8:
        img = pixels.to(torch.float32) / 255.0
    elif pixels.dtype.is_floating_point:
        img = pixels.to(torch.float32)
        if not torch.isfinite(img).all():
            raise ValueError(f"{key!r} holds NaN or inf values (shape {tuple(pixels.shape)}, dtype {pixels.dtype}).")
        lo, hi = float(img.min()), float(img.max())
        if lo < 0.0 or hi > 1.0:
            raise ValueError(
                f"{key!r} as float must lie in [0, 1] (negative intensities are not physical), "
                f"got values in [{lo:.4g}, {hi:.4g}] (dtype {pixels.dtype})."
            )
    else:
        raise ValueError(f"{key!r} must be uint8 or floating point, got dtype {pixels.dtype}.")
    if nd == 3:
        w = torch.tensor(BT601, dtype=img.dtype, device=img.device)
        img = img @ w
    return img


def read_time(td: TensorDictBase, key: str = "time") -> torch.Tensor:
    """Simulated time ``[*B, 1]`` (or ``[*B]``) -> float64 ``[N]`` (batch flattened)."""
    t = td.get(key, None)
    if t is None:
        raise KeyError(f"expected a simulated-time entry {key!r} (seconds since episode start) in the TensorDict.")
    shape = tuple(td.batch_size)
    if tuple(t.shape) not in (shape, shape + (1,)) or not t.dtype.is_floating_point:
        raise ValueError(
            f"{key!r} must be a float tensor of shape {shape + (1,)} (simulated seconds), "
            f"got shape {tuple(t.shape)} and dtype {t.dtype}."
        )
    t = t.reshape(-1).to(torch.float64)
    if not torch.isfinite(t).all():
        raise ValueError(f"{key!r} holds NaN or inf values: {t.tolist()[:8]}.")
    return t


def reset_rows(tensordict: TensorDictBase, reset_key: str = "_reset") -> torch.Tensor:
    """The reset mask of a ``_reset`` call, flattened to ``[N]`` (all true when absent)."""
    batch = tuple(tensordict.batch_size)
    r = tensordict.get(reset_key, None)
    if r is None:
        return torch.ones(int(torch.Size(batch).numel()), dtype=torch.bool)
    if r.ndim > len(batch):
        r = r.reshape(*batch, -1).any(-1)
    return r.reshape(-1).to(torch.bool)


def make_generator(seed: int | None) -> torch.Generator:
    g = torch.Generator()
    if seed is None:
        g.seed()
    else:
        g.manual_seed(int(seed))
    return g


def check_positive(name: str, value: float, allow_zero: bool = True) -> float:
    value = float(value)
    ok = value >= 0 if allow_zero else value > 0
    if not ok or value != value:
        expected = "a non-negative number" if allow_zero else "a positive number"
        raise ValueError(f"{name} must be {expected}, got {value}.")
    return value


def sensor_size_from_parent(transform, sensor_size, pixels_key: str = "pixels") -> tuple[int, int]:
    """``(W, H)`` from the argument or, failing that, from the parent env's ``pixels`` spec."""
    if sensor_size is not None:
        w, h = (int(s) for s in sensor_size)
        if w <= 0 or h <= 0:
            raise ValueError(f"sensor_size must be (width, height) with positive entries, got {tuple(sensor_size)}.")
        return w, h
    parent = transform.parent
    if parent is not None:
        spec = parent.full_observation_spec.get(pixels_key, None)
        if spec is not None:
            shape = spec.shape[len(parent.batch_size):]
            h, w = (shape[0], shape[1])
            return int(w), int(h)
    raise ValueError(
        f"{type(transform).__name__} needs the sensor size: pass sensor_size=(width, height), or use it in an env "
        f"whose observation spec has {pixels_key!r}."
    )


def random_events(
    counts: torch.Tensor,
    pixels: torch.Tensor | int,
    width: int,
    generator: torch.Generator,
    polarity: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Events at random times inside each env's window, ``counts[i]`` for env ``i``.

    ``pixels`` is either the number of pixels (uniform over ``H * W``) or a tensor of candidate pixel
    indices (drawn uniformly from). Returns ``(env [E] int64, frac [E] float64, xyp [E, 3] float32)``,
    unsorted, where ``frac`` is the position in the window (0 = start, 1 = end).
    """
    counts = counts.to(torch.int64)
    env = torch.repeat_interleave(torch.arange(counts.numel()), counts)
    e = env.numel()
    if isinstance(pixels, int):
        pix = torch.randint(pixels, (e,), generator=generator)
    else:
        pix = pixels[torch.randint(pixels.numel(), (e,), generator=generator)]
    frac = torch.rand(e, generator=generator, dtype=torch.float64)
    if polarity is None:
        p = torch.randint(2, (e,), generator=generator).float() * 2 - 1
    else:
        p = torch.full((e,), float(polarity))
    xyp = torch.stack([(pix % width).float(), (pix // width).float(), p], -1)
    return env, frac, xyp


def assemble(
    env: torch.Tensor, frac: torch.Tensor, xyp: torch.Tensor, t0: torch.Tensor, dt: torch.Tensor, num_envs: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sort events by (env, time) and build the CSR table; ``t = t0[env] + frac * dt[env]``."""
    order = torch.argsort(env.to(torch.float64) * 2.0 + frac, stable=True)
    env, frac, xyp = env[order], frac[order], xyp[order]
    t = (t0[env] + frac * dt[env]).to(torch.float32)
    values = torch.stack([xyp[:, 0], xyp[:, 1], t, xyp[:, 2]], -1)
    from evrl.events import counts_to_offsets

    return values, counts_to_offsets(torch.bincount(env, minlength=num_envs))
