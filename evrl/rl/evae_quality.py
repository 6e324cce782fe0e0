"""What an eVAE has learnt, measured on held-out windows: reconstruction against the best constant image, where
the events are, and a latent probe of what the env knows and a policy needs.

* :func:`reconstruction_metrics`: the reconstruction's mean squared error over that of the best constant predictor,
  the mean target image of the same windows (``recon_ratio``; below 1 the eVAE learnt something about each window,
  1 is a blank mean image) beside :func:`rank_k_ratio`, what the best linear code as wide as the latent reaches on
  the same windows (``rank_k_ratio``) and what the window before it in the same flight predicts
  (:func:`previous_window_ratio`), and how well the reconstruction places the pixels that had an event: the AUROC of
  ``|reconstruction|`` as a score for "this pixel had an event" (0.5: chance) and ``iou_at_k``, the IoU of the
  ``k`` highest-scoring pixels with the ``k`` pixels that had an event (a threshold-free IoU).
* :func:`latent_probe`: regressions from a latent to per-step labels (the lane offset, the nearest visible
  obstacle's distance and bearing; :data:`evrl.data.collect.LABEL_NAMES`), fit on some episodes and scored by R²
  on the others, linear (least squares) and a small MLP; :func:`evaluate_evae` runs both on an eVAE, on a
  random untrained eVAE of the same shape (the control that says what pretraining added) and on the raw event
  counts of an 8x8 grid (:func:`event_count_grid`: what the events tell a probe without any learning).

Examples:
    >>> import torch
    >>> target = torch.zeros(2, 1, 4, 4); target[0, 0, 1, 1] = 1.0; target[1, 0, 2, 2] = 1.0
    >>> m = reconstruction_metrics(target, target)          # a perfect reconstruction
    >>> m["recon_ratio"], m["auroc"], m["iou_at_k"]
    (0.0, 1.0, 1.0)
    >>> m = reconstruction_metrics(target.mean(0, keepdim=True).expand(2, 1, 4, 4), target)  # the mean image
    >>> m["recon_ratio"]
    1.0
    >>> x = torch.linspace(-1, 1, 40)[:, None]
    >>> r2 = latent_probe(x, torch.cat([3 * x + 1, x.sin()], 1), torch.arange(40) % 4, ["line", "sine"])
    >>> round(r2["linear"]["line"], 6)
    1.0
"""
from __future__ import annotations

import logging
import math
import pathlib
from collections.abc import Sequence

import torch
from torch import nn

from evrl import events as ev

log = logging.getLogger(__name__)


def _squared_errors(recon: torch.Tensor, target: torch.Tensor) -> tuple[float, float, float]:
    """The reconstruction's mean squared error, that of the mean target image of these windows (float64), and their
    ratio (NaN when the targets do not vary)."""
    recon, target = recon.double(), target.double()
    mse, baseline = float((recon - target).pow(2).mean()), float((target - target.mean(0, keepdim=True)).pow(2).mean())
    return mse, baseline, mse / baseline if baseline > 0 else math.nan


def reconstruction_metrics(recon: torch.Tensor, target: torch.Tensor, hit: torch.Tensor | None = None
                           ) -> dict[str, float]:
    """Reconstructions against targets, both ``[N, C, H, W]``; see the module docstring for each number.

    ``recon_ratio`` divides by the error of the mean target image of these same ``N`` windows (the best constant
    predictor of them), so it is strict: a constant learnt on other data scores >= 1. ``auroc`` and ``iou_at_k``
    score the pixels that had an event, ``hit`` (boolean, the target's shape; default: where the target is nonzero,
    which a blurred target is around its events too). ``auroc`` is NaN when every pixel (or none) had an event;
    ``iou_at_k`` averages the windows that have at least one event pixel.
    """
    if recon.shape != target.shape or recon.dim() != 4:
        raise ValueError(f"recon and target must be [N, C, H, W] of one shape, got {tuple(recon.shape)} and "
                         f"{tuple(target.shape)}.")
    if hit is not None and hit.shape != target.shape:
        raise ValueError(f"hit {tuple(hit.shape)} must have the target's shape {tuple(target.shape)}.")
    mse, baseline, ratio = _squared_errors(recon, target)
    hit = (target != 0 if hit is None else hit).flatten(1)
    score = recon.double().flatten(1).abs()
    return {"recon_mse": mse, "mean_image_mse": baseline,
            "recon_ratio": ratio,
            "auroc": auroc(score.reshape(-1), hit.reshape(-1)), "iou_at_k": iou_at_k(score, hit),
            "event_pixel_fraction": float(hit.double().mean()), "windows": int(target.shape[0])}


def rank_k_ratio(target: torch.Tensor, k: int) -> float:
    """The squared error of the best rank-``k`` affine reconstruction of ``target`` ``[N, ...]`` (the mean image
    plus its ``k`` leading principal components, fit on these same windows) over that of the mean image alone.

    A reference for ``recon_ratio``: a linear code as wide as the latent, with the advantage of an in-sample fit.
    When it stays near 1, the windows differ mostly in what no ``k`` numbers describe (here: which pixels of an edge
    fired in one short window), and a low ``recon_ratio`` is out of reach for any code of that width that a linear
    decoder reads; the eVAE's nonlinear decoder may beat it, but it calibrates the target.
    """
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}.")
    x = target.reshape(target.shape[0], -1).double()
    x = x - x.mean(0, keepdim=True)
    s2 = torch.linalg.svdvals(x).pow(2)
    total = float(s2.sum())
    return float(s2[k:].sum()) / total if total > 0 else math.nan


def previous_window_ratio(target: torch.Tensor, episodes: torch.Tensor, sigma: float = 1.0) -> float:
    """A scene-aware reference for ``recon_ratio``: each window predicted from the window before it in the same
    flight (the same obstacles seen 1 control period earlier), blurred by a Gaussian of ``sigma`` pixels and scaled
    by the one least-squares factor about the mean image; its squared error over the mean image's, on the windows
    that have a predecessor. ``target`` ``[N, C, H, W]`` in time order, ``episodes`` ``[N]``.

    It knows where the edges are to within a step's motion but not which of their pixels fire next: near 1, the
    windows' differences are mostly that draw, which no code of the scene predicts either.
    """
    if target.dim() != 4 or episodes.shape != (target.shape[0],):
        raise ValueError(f"target must be [N, C, H, W] and episodes [N], got {tuple(target.shape)} and "
                         f"{tuple(episodes.shape)}.")
    if not sigma >= 0:
        raise ValueError(f"sigma must be >= 0, got {sigma}.")
    has_prev = torch.zeros(target.shape[0], dtype=torch.bool)
    has_prev[1:] = episodes[1:] == episodes[:-1]
    idx = has_prev.nonzero().squeeze(1)
    if idx.numel() < 2:
        return math.nan
    x = target.double()
    cur = x[idx]
    mean = cur.mean(0, keepdim=True)
    prev = x[idx - 1] - mean
    if sigma > 0:
        r = max(1, math.ceil(3 * sigma))
        k = torch.arange(-r, r + 1, dtype=torch.float64)
        g = torch.exp(-k ** 2 / (2 * sigma ** 2))
        g = g / g.sum()
        n, c, h, w = prev.shape
        flat = prev.reshape(n * c, 1, h, w)
        flat = nn.functional.conv2d(flat, g.view(1, 1, 1, -1), padding=(0, r))
        prev = nn.functional.conv2d(flat, g.view(1, 1, -1, 1), padding=(r, 0)).reshape(n, c, h, w)
    centred = cur - mean
    denom = float(prev.pow(2).sum())
    scale = float((prev * centred).sum()) / denom if denom > 0 else 0.0
    baseline = float(centred.pow(2).sum())
    return float((centred - scale * prev).pow(2).sum()) / baseline if baseline > 0 else math.nan


def auroc(score: torch.Tensor, label: torch.Tensor) -> float:
    """The area under the ROC curve of ``score`` for boolean ``label``: the probability that a random positive
    scores above a random negative, ties counting half (the Mann-Whitney U statistic, from average ranks)."""
    score, label = score.reshape(-1), label.reshape(-1).bool()
    n_pos = int(label.sum())
    n_neg = label.numel() - n_pos
    if n_pos == 0 or n_neg == 0:
        return math.nan
    ordered, order = torch.sort(score)
    _, counts = torch.unique_consecutive(ordered, return_counts=True)
    # the average rank (1-based) of each run of equal scores: ties share the mean of the ranks they span
    ends = counts.cumsum(0).double()
    rank = torch.repeat_interleave(ends - (counts.double() - 1) / 2, counts)
    u = float(rank[label[order]].sum()) - n_pos * (n_pos + 1) / 2
    return u / (n_pos * n_neg)


def iou_at_k(score: torch.Tensor, hit: torch.Tensor) -> float:
    """Per row of ``score`` ``[N, P]``: the IoU of its ``k`` top-scoring pixels with the ``k`` pixels of ``hit``,
    ``k`` being the row's number of hits (ties broken by position); the mean over rows with ``k > 0``."""
    k = hit.sum(1)
    rows = k > 0
    if not bool(rows.any()):
        return math.nan
    order = torch.sort(score[rows], dim=1, descending=True, stable=True).indices
    rank = torch.empty_like(order).scatter_(1, order, torch.arange(order.shape[1]).expand_as(order))
    top = rank < k[rows, None]
    inter = (top & hit[rows]).sum(1).double()
    return float((inter / (2 * k[rows].double() - inter)).mean())


def r2_score(pred: torch.Tensor, y: torch.Tensor) -> float:
    """1 - SS_res / SS_tot, the total about ``y``'s own mean (negative: worse than predicting that mean)."""
    ss_tot = float((y - y.mean()).pow(2).sum())
    return 1.0 - float((pred - y).pow(2).sum()) / ss_tot if ss_tot > 0 else math.nan


def _split(groups: torch.Tensor, test_fraction: float, seed: int) -> torch.Tensor:
    """A boolean test mask that takes whole groups (episodes): windows of one flight never straddle the split."""
    ids = torch.unique(groups)
    if ids.numel() < 2:
        raise ValueError(f"the probe needs windows from at least 2 episodes to hold some out, got {ids.numel()}.")
    perm = ids[torch.randperm(ids.numel(), generator=torch.Generator().manual_seed(seed))]
    n_test = min(max(1, round(test_fraction * ids.numel())), ids.numel() - 1)
    return torch.isin(groups, perm[:n_test])


def _fit_linear(x: torch.Tensor, y: torch.Tensor, x_test: torch.Tensor) -> torch.Tensor:
    a = torch.cat([x, torch.ones(x.shape[0], 1, dtype=x.dtype)], 1)
    coef = torch.linalg.lstsq(a, y[:, None], driver="gelsd").solution
    return (torch.cat([x_test, torch.ones(x_test.shape[0], 1, dtype=x.dtype)], 1) @ coef).squeeze(1)


def _fit_mlp(x: torch.Tensor, y: torch.Tensor, fit: torch.Tensor, seed: int, hidden: int = 64, steps: int = 800,
             weight_decay: float = 1e-4) -> torch.Tensor:
    """One small MLP (two tanh layers) from ``x`` to every column of ``y`` at once, fit on the rows ``fit`` with the
    NaN labels masked out of the loss; its predictions for every row."""
    x, y = x.float(), y.float()
    known = ~torch.isnan(y) & fit[:, None]
    target = torch.nan_to_num(y)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        net = nn.Sequential(nn.Linear(x.shape[1], hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                            nn.Linear(hidden, y.shape[1]))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3, weight_decay=weight_decay)
    with torch.enable_grad():
        for _ in range(steps):  # full batch: a few thousand windows of a few numbers
            err = (net(x[fit]) - target[fit]).pow(2) * known[fit]
            loss = err.sum() / known.sum().clamp(min=1)
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        return net(x).double()


def _label_scale(y: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each label column's mean and standard deviation over its fitting ``rows`` ``[S, K]`` (0 and 1 where there
    are too few), the probes' standardisation."""
    ym = torch.stack([y[rows[:, k], k].mean() if rows[:, k].any() else y.new_tensor(0.0) for k in range(y.shape[1])])
    ys = torch.stack([y[rows[:, k], k].std() if int(rows[:, k].sum()) > 1 else y.new_tensor(1.0)
                      for k in range(y.shape[1])]).clamp(min=1e-12)
    return ym, ys


def latent_probe(latents: torch.Tensor, labels: torch.Tensor, groups: torch.Tensor, names: Sequence[str],
                 test_fraction: float = 0.3, seed: int = 0, mlp: bool = True) -> dict[str, dict[str, float]]:
    """R² on held-out groups of regressions from ``latents`` ``[S, D]`` to each label column of ``labels``
    ``[S, K]`` (named ``names``): ``{"linear": {name: r2}, "mlp": {...}, "windows": {name: (fit, test)}}``.

    ``groups`` ``[S]`` (episode ids) decides the split: a fraction ``test_fraction`` of the groups, drawn from
    ``seed``, is held out. Windows whose label is NaN (no obstacle in view) are left out of that label's probe
    and counted. Inputs and labels are standardised on the fitting windows.
    """
    if latents.dim() != 2 or labels.dim() != 2 or labels.shape[0] != latents.shape[0] \
            or groups.shape != (latents.shape[0],) or labels.shape[1] != len(names):
        raise ValueError(f"latents [S, D], labels [S, K={len(names)}] and groups [S] must agree, got "
                         f"{tuple(latents.shape)}, {tuple(labels.shape)} and {tuple(groups.shape)}.")
    test = _split(groups, test_fraction, seed)
    x = latents.double()
    mu, sd = x[~test].mean(0), x[~test].std(0).clamp(min=1e-12)
    x = (x - mu) / sd
    out: dict[str, dict] = {"linear": {}, "mlp": {}, "windows": {}}
    y = labels.double()
    ok = ~torch.isnan(y)
    fit_rows = ok & ~test[:, None]
    ym, ys = _label_scale(y, fit_rows)
    yz = (y - ym) / ys
    pred_mlp = _fit_mlp(x, yz, ~test, seed) if mlp else None
    for k, name in enumerate(names):
        fit, held = fit_rows[:, k], ok[:, k] & test
        out["windows"][name] = (int(fit.sum()), int(held.sum()))
        if int(fit.sum()) < x.shape[1] + 2 or int(held.sum()) < 2:
            out["linear"][name] = out["mlp"][name] = math.nan
            continue
        out["linear"][name] = r2_score(_fit_linear(x[fit], yz[fit, k], x[held]), yz[held, k])
        if mlp:
            out["mlp"][name] = r2_score(pred_mlp[held, k], yz[held, k])
    return out


def latent_probe_cv(latents: torch.Tensor, labels: torch.Tensor, groups: torch.Tensor, names: Sequence[str],
                    folds: int = 5, seed: int = 0, mlp: bool = False) -> dict[str, dict]:
    """The probes of :func:`latent_probe`, cross-validated over whole groups (episodes): the groups are dealt
    into ``folds`` folds (shuffled by ``seed``); each fold's windows are predicted by a regression fit on the other
    folds (inputs and label standardised on those), so every window gets an out-of-fold prediction.

    Returns ``{"r2": {name: R² of all out-of-fold predictions}, "fold_r2": {name: [R² per fold]}, "folds": n}``
    for the linear probe and, with ``mlp=True``, ``"mlp_r2"`` and ``"mlp_fold_r2"`` for the small MLP (one per
    fold, fit on that fold's other folds, every label at once as in :func:`latent_probe`).
    One 70/30 split of a few dozen flights moves the R² by more than the differences it is read for (the shipped
    mixed-window eVAE's bearing: 0.42 on one 24-flight held-out set, 0.29 on another); the out-of-fold R² uses
    every flight, and the per-fold values show the spread.
    """
    if latents.dim() != 2 or labels.dim() != 2 or labels.shape[0] != latents.shape[0] \
            or groups.shape != (latents.shape[0],) or labels.shape[1] != len(names):
        raise ValueError(f"latents [S, D], labels [S, K={len(names)}] and groups [S] must agree, got "
                         f"{tuple(latents.shape)}, {tuple(labels.shape)} and {tuple(groups.shape)}.")
    ids = torch.unique(groups)
    if not 2 <= folds <= ids.numel():
        raise ValueError(f"folds must lie in [2, {ids.numel()}] (the number of episodes), got {folds}.")
    order = torch.randperm(ids.numel(), generator=torch.Generator().manual_seed(seed))
    fold_of_id = torch.empty(ids.numel(), dtype=torch.long)
    fold_of_id[order] = torch.arange(ids.numel()) % folds
    fold = fold_of_id[torch.searchsorted(ids, groups)]  # any group ids, in any order
    x_all, y_all = latents.double(), labels.double()
    out: dict[str, dict] = {"r2": {}, "fold_r2": {}, "folds": folds}
    for k, name in enumerate(names):
        ok = ~torch.isnan(y_all[:, k])
        pred = torch.full((x_all.shape[0],), math.nan, dtype=torch.float64)
        per_fold = []
        for f in range(folds):
            fit, held = ok & (fold != f), ok & (fold == f)
            if int(fit.sum()) < x_all.shape[1] + 2 or int(held.sum()) < 2:
                per_fold.append(math.nan)
                continue
            mu, sd = x_all[fit].mean(0), x_all[fit].std(0).clamp(min=1e-12)
            ym, ys = y_all[fit, k].mean(), y_all[fit, k].std().clamp(min=1e-12)
            z = _fit_linear((x_all[fit] - mu) / sd, (y_all[fit, k] - ym) / ys, (x_all[held] - mu) / sd)
            pred[held] = z * ys + ym
            per_fold.append(r2_score(pred[held], y_all[held, k]))
        known = ok & ~torch.isnan(pred)
        out["r2"][name] = r2_score(pred[known], y_all[known, k]) if int(known.sum()) > 1 else math.nan
        out["fold_r2"][name] = per_fold
    if mlp:
        out.update(_mlp_cv(x_all, y_all, fold, folds, names, seed))
    return out


def _mlp_cv(x: torch.Tensor, y: torch.Tensor, fold: torch.Tensor, folds: int, names: Sequence[str],
            seed: int) -> dict[str, dict]:
    """:func:`latent_probe_cv`'s MLP: out-of-fold predictions of one MLP per fold (inputs and labels standardised
    on the fold's fitting windows, NaN labels masked out of its loss)."""
    ok = ~torch.isnan(y)
    pred = torch.full_like(y, math.nan)
    per_fold: dict[str, list[float]] = {name: [] for name in names}
    for f in range(folds):
        fit, held = fold != f, fold == f
        known = ok & fit[:, None]
        if int(fit.sum()) < x.shape[1] + 2 or int(held.sum()) < 2:
            for name in names:
                per_fold[name].append(math.nan)
            continue
        mu, sd = x[fit].mean(0), x[fit].std(0).clamp(min=1e-12)
        ym, ys = _label_scale(y, known)
        z = _fit_mlp((x - mu) / sd, (y - ym) / ys, fit, seed + f)
        pred[held] = (z * ys + ym)[held]
        for k, name in enumerate(names):
            rows = held & ok[:, k]
            per_fold[name].append(r2_score(pred[rows, k], y[rows, k]) if int(rows.sum()) > 1 else math.nan)
    r2 = {}
    for k, name in enumerate(names):
        rows = ok[:, k] & ~torch.isnan(pred[:, k])
        r2[name] = r2_score(pred[rows, k], y[rows, k]) if int(rows.sum()) > 1 else math.nan
    return {"mlp_r2": r2, "mlp_fold_r2": per_fold}


def paired_fold_gain(cv: dict[str, dict], model: str = "evae") -> dict[str, dict]:
    """Per fold, ``model``'s out-of-fold R² minus each other input's on the same fold (the folds of
    :func:`latent_probe_cv` with one seed are the same flights for every input): ``{other: {probe: {label:
    [gain per fold]}}}`` for the linear probe (``"linear"``) and, where fit, the MLP (``"mlp"``). A gain of one
    sign in every fold says more than two R²s whose fold ranges overlap: the folds' own difficulty cancels."""
    out: dict[str, dict] = {}
    for other, res in cv.items():
        if other == model:
            continue
        out[other] = {}
        for probe, key in (("linear", "fold_r2"), ("mlp", "mlp_fold_r2")):
            if key in res and key in cv[model]:
                out[other][probe] = {name: [a - b for a, b in zip(cv[model][key][name], res[key][name])]
                                     for name in res[key]}
    return out


@torch.no_grad()
def encode_steps(model, ds, index: torch.Tensor | None = None, chunk: int = 1024, decode: bool = True):
    """``(mu [S, D], reconstruction [S, 1, H, W], events image [S, 1, H, W])`` of the dataset's steps (one control
    period each, as a policy's encoder sees them), event images of the eVAE's own ``target_mode`` (its decoder's
    target is ``model.target`` of them: the same, or blurred); ``decode=False``: ``mu`` alone (the others None)."""
    from evrl.transforms.frames import event_frame

    index = torch.arange(len(ds)) if index is None else torch.as_tensor(index)
    w, h = ds.sensor_size
    was_training = model.training
    model.eval()
    mus, recons, targets = [], [], []
    for part in index.split(chunk):
        values, offsets, window = ds.steps(part, relative=True)
        mu, _ = model.encode(values, offsets, window)
        mus.append(mu)
        if decode:
            recons.append(model.decode(mu))
            targets.append(event_frame(values, offsets, window.float(), w, h, model.config.target_mode))
    model.train(was_training)
    if not decode:
        return torch.cat(mus), None, None
    return torch.cat(mus), torch.cat(recons), torch.cat(targets)


@torch.no_grad()
def event_count_grid(ds, cells: int = 8, chunk: int = 1024) -> torch.Tensor:
    """A reference input for the probe: each step's events counted on a ``cells x cells`` grid, ``log1p`` of the
    counts, ``[S, cells**2]`` (64 numbers for 8x8): what a probe reads from the raw event image without any
    learning, so the latent's R² can be read against it."""
    from evrl.transforms.frames import event_frame

    w, h = ds.sensor_size
    if w % cells or h % cells:
        raise ValueError(f"cells={cells} must divide the sensor size {ds.sensor_size}.")
    out = []
    for part in torch.arange(len(ds)).split(chunk):
        values, offsets, window = ds.steps(part, relative=True)
        img = event_frame(values, offsets, window.float(), w, h, "count").sum(1, keepdim=True)
        out.append(torch.log1p(torch.nn.functional.avg_pool2d(img, (h // cells, w // cells)) * (h * w) / cells ** 2))
    return torch.cat(out).flatten(1)


def course_of_steps(ds) -> list[str]:
    """The course of each step of a :func:`~evrl.data.collect.collect_events` dataset (its metadata's
    ``course_steps``, or the even split that collection makes when an older dataset lacks them)."""
    meta = ds.meta.get("metadata", {})
    courses = meta.get("courses")
    if not courses:
        raise ValueError(f"{ds.path} records no courses in its metadata: it was not written by collect_events.")
    counts = meta.get("course_steps")
    if counts is None:
        from evrl.data.collect import even_split

        counts = even_split(len(ds), len(courses))
    if sum(counts) != len(ds):
        raise ValueError(f"{ds.path}: course_steps {counts} do not add up to its {len(ds)} steps.")
    return [c for c, k in zip(courses, counts) for _ in range(k)]


def evaluate_evae(model, ds, random_model=None, seed: int = 0, mlp: bool = True) -> dict:
    """Every number of this module for ``model`` on the labelled held-out dataset ``ds`` (per course and overall),
    and the latent probe of ``random_model`` (an untrained eVAE of the same shape) beside it."""
    if not ds.label_names:
        raise ValueError(f"{ds.path} has no labels: collect held-out data with collect_events(labels=True).")
    _, steps = ds.tensordict()
    labels, episodes = steps["labels"].clone(), steps["episode"].clone()
    course = course_of_steps(ds)
    mu, recon, events_image = encode_steps(model, ds)
    target, blurred = model.target(events_image), model.config.target_blur_px > 0

    def metrics(rows: torch.Tensor) -> dict:  # the reconstruction's numbers and both references on ``rows``
        out = {**reconstruction_metrics(recon[rows], target[rows], hit=events_image[rows] != 0),
               "rank_k_ratio": rank_k_ratio(target[rows], mu.shape[1]),
               "previous_window_ratio": previous_window_ratio(target[rows], episodes[rows])}
        if blurred:  # the same reconstruction against the event image itself, unblurred
            out["recon_ratio_unblurred"] = _squared_errors(recon[rows], events_image[rows])[2]
        return out

    result = {"reconstruction": {"all": metrics(torch.ones(len(course), dtype=torch.bool))}, "probe": {}}
    for c in dict.fromkeys(course):
        result["reconstruction"][c] = metrics(torch.tensor([k == c for k in course]))
    result["probe"]["evae"] = latent_probe(mu, labels, episodes, ds.label_names, seed=seed, mlp=mlp)
    if random_model is not None:
        mu_r, _, _ = encode_steps(random_model, ds, decode=False)
        result["probe"]["random_evae"] = latent_probe(mu_r, labels, episodes, ds.label_names, seed=seed, mlp=mlp)
        result["latent_std"] = {"evae": mu.std(0).tolist(), "random_evae": mu_r.std(0).tolist()}
    grid = event_count_grid(ds, cells=8)
    result["probe"]["event_image_8x8"] = latent_probe(grid, labels, episodes, ds.label_names, seed=seed, mlp=mlp)
    folds = min(5, int(torch.unique(episodes).numel()))
    if folds >= 2:  # the linear probe cross-validated over every flight (latent_probe_cv)
        inputs = {"evae": mu, "event_image_8x8": grid, **({"random_evae": mu_r} if random_model is not None else {})}
        result["probe_cv"] = {k: latent_probe_cv(v, labels, episodes, ds.label_names, folds=folds, seed=seed,
                                                 mlp=mlp) for k, v in inputs.items()}
        result["probe_cv_paired"] = paired_fold_gain(result["probe_cv"], "evae")
    result["label_names"] = ds.label_names
    result["events_per_window"] = float(ev.counts_to_offsets(steps["count"])[-1]) / max(len(ds), 1)
    return result


def heldout_dataset(path: str | pathlib.Path | None, steps: int, courses: Sequence[str], control_hz: float,
                    threshold: float, seed: int, progress: bool = True):
    """The labelled held-out :class:`~evrl.data.EventDataset` at ``path``, collected first when it is not there:
    the held-out lane with its obstacles placed afresh every episode, flights seeded from ``seed`` (so neither
    the windows nor the layouts are any a pretraining saw). ``path=None`` names it by camera and seed under
    ``outputs/evae_heldout``. An existing dataset whose camera differs is refused."""
    from evrl.data import EventDataset
    from evrl.data.collect import collect_events

    courses = [str(c) for c in courses]
    path = pathlib.Path(path or f"outputs/evae_heldout/{'-'.join(courses)}_{control_hz:g}hz_c{threshold:g}"
                                f"_seed{seed}_{steps}")
    if not (path / "meta.json").exists():
        collect_events(path, steps, courses=courses, control_hz=control_hz, threshold=threshold, seed=seed,
                       lane="heldout", labels=True, randomize_layout=True, progress=progress, overwrite=True)
    ds = EventDataset(path)
    meta = ds.meta.get("metadata", {})
    for key, want in (("control_hz", control_hz), ("threshold", threshold)):
        if key in meta and float(meta[key]) != float(want):
            raise ValueError(f"{path} was collected with {key}={meta[key]}, but {want} was asked for: "
                             f"collect held-out data for this camera (another data path).")
    return ds


def write_quality_figures(model, ds, result: dict, out: str | pathlib.Path, per_course: int = 8) -> dict:
    """Held-out reconstructions of each course (``per_course`` windows spread over its steps) and the probe's
    bars; returns the paths."""
    from evrl.plots import probe_bars, reconstruction_grid

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    course = course_of_steps(ds)
    _, steps = ds.tensordict()
    figs = {}
    for c in dict.fromkeys(course):
        rows = torch.tensor([k == c for k in course]).nonzero().squeeze(1)
        busy = rows[steps["count"][rows] > 0]  # an empty window shows nothing either way
        pick = busy[torch.linspace(0, busy.numel() - 1, per_course).round().long()] if busy.numel() else rows[:0]
        _, recon, events_image = encode_steps(model, ds, pick)
        m = result["reconstruction"][c]
        figs[f"reconstructions_{c}"] = out / f"reconstructions_{c}.png"
        blurred = model.config.target_blur_px > 0
        reconstruction_grid(model.target(events_image), recon, figs[f"reconstructions_{c}"], model.signed,
                            f"held-out {c}: target vs reconstruction (recon/mean-image error "
                            f"{m['recon_ratio']:.2f}, AUROC {m['auroc']:.2f})",
                            events=events_image if blurred else None)
    figs["probe"] = out / "probe.png"
    probe_bars(result["probe"], figs["probe"])
    return figs
