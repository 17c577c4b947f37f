"""The model card of a registered version: what it was trained on, what its own test split
measured per horizon, how it post-processes, and the domain it is valid in.

``log_monitor`` writes it as the run's ``model_card.md`` and as the registry version's
description, so a user choosing a version in the MLflow UI sees what it promises.
"""

from __future__ import annotations

import numpy as np

#: what each label mode means
LABELS = {"at": "safe at step t+k", "through": "safe at every step from t to t+k"}


def _num(metrics: dict, key: str, fmt: str = ".3f") -> str:
    value = metrics.get(key)
    return "–" if value is None or not np.isfinite(value) else format(value, fmt)


def _sharpness(low: np.ndarray) -> str:
    """A domain's sharpness bound in words: per direction, or both pooled."""
    if low.size == 1:
        return f"{low[0]:.3f} (both directions pooled)"
    return f"{low[0]:.3f} down the frame and {low[1]:.3f} across it"


def model_card(monitor, run, name: str, version: str) -> str:
    """The card (Markdown) of ``monitor`` registered as ``name`` v``version`` from ``run``
    (an MLflow ``Run``: its tags and metrics)."""
    tags, m = run.data.tags, run.data.metrics
    label = tags.get("label", monitor.label)
    post = monitor.postprocessor
    ks = list(monitor.horizons)
    alpha = post.conformal.config.alpha
    units = ", ".join(f"{s} {int(m[f'data/units_{s}'])}" for s in
                      ("train", "stop", "cal", "val", "test") if f"data/units_{s}" in m)
    lines = [
        f"# {name} v{version}",
        "",
        f"P(safe) of a **{tags.get('system', monitor.info.get('system', '?'))}** robot "
        f"{', '.join(map(str, ks))} steps ahead from its last {monitor.window} "
        f"{monitor.image_size}x{monitor.image_size} camera frames and actions, calibrated, "
        f"with a conformal interval meant to hold in each bin at {1 - alpha:.0%}: a claim "
        "about the windows whose chance falls in that bin, on average, not about one window "
        f"alone{_widest(post)} (the bins' edges are below).",
        "",
        "## Trained on",
        "",
        "| | |",
        "|---|---|",
        f"| data (store and split key) | `{tags.get('data_key', '?')}` |",
        f"| episodes (or blocks) per split | {units or '?'} |",
        f"| label | `{label}`: {LABELS.get(label, label)}; {tags.get('episode_ends', '')} |",
        f"| model | {tags.get('model', '?')}: encoder {tags.get('encoder', '?')}, "
        f"{tags.get('evaluator', '?')} |",
        f"| seed, commit, run | {tags.get('seed', '?')}, "
        f"`{tags.get('mlflow.source.git.commit', '?')[:12]}`, `{run.info.run_id}` |",
        "",
        "## Its own test split, per horizon",
        "",
        "Test episodes were not used to fit or choose anything. The bound columns are for "
        "the deployed (valid) bounds; a bin verdict says whether the test split's gap in "
        "that bin stays within the bound, or misses it within or beyond the test split's "
        "own noise (`conformal.bin_report`).",
        "",
        "| horizon | F1 | FPR | alarm F1 | alarm FPR | ECE raw | ECE calibrated | mean bound "
        "| coverage | bins covered / missed within noise / beyond |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for k in ks:
        bins = "/".join(_num(m, f"conformal/valid/bins_{v}_k{k}", ".0f")
                        for v in ("covered", "missed_within_noise", "missed_beyond_noise"))
        lines.append(
            f"| {k} | {_num(m, f'test/f1_k{k}')} | {_num(m, f'test/fpr_k{k}')} | "
            f"{_num(m, f'test/f1_alarm_k{k}')} | {_num(m, f'test/fpr_alarm_k{k}')} | "
            f"{_num(m, f'test/ece_raw_k{k}')} | {_num(m, f'test/ece_calibrated_k{k}')} | "
            f"{_num(m, f'conformal/valid/mean_bound_k{k}')} | "
            f"{_num(m, f'conformal/valid/coverage_k{k}')} | {bins} |")
    if "test/episodes/drives" in m:
        lines += [
            "",
            f"Per drive, the alarm as served on the {_num(m, 'test/episodes/drives', '.0f')} "
            "test drives (`test/episodes/*`; the first frames, warming up, are not counted):",
            "",
            "| horizon | incidents | warned | lead median (p10), steps | good runs interrupted "
            "| nuisance alarms / 1,000 steps | toggles / 1,000 steps |",
            "|---|---|---|---|---|---|---|",
            *(f"| {s} | {_num(m, f'test/episodes/incidents_{s}', '.0f')} | "
              f"{_num(m, f'test/episodes/warned_{s}')} | "
              f"{_num(m, f'test/episodes/lead_median_{s}', '.0f')} "
              f"({_num(m, f'test/episodes/lead_p10_{s}', '.0f')}) | "
              f"{_num(m, f'test/episodes/interrupted_{s}')} of "
              f"{_num(m, f'test/episodes/good_runs_{s}', '.0f')} | "
              f"{_num(m, f'test/episodes/nuisance_per_1000_{s}', '.1f')} | "
              f"{_num(m, f'test/episodes/toggles_per_1000_{s}', '.1f')} |"
              for s in [*(f"k{k}" for k in ks), "any"])]
    calibrators = [c.name for c in post.calibration.calibrators] or ["none"] * len(ks)
    bins = [len(b.bounds) for b in post.bounds] if post.bounds else \
        post.conformal.chosen_q or [post.conformal.config.q] * len(ks)
    thresholds = post.alarm.thresholds or [post.threshold] * len(ks)
    config = post.alarm.config
    lines += [
        "",
        "## How it answers",
        "",
        "| horizon | calibrator | conformal bins (their edges in P(safe)) | alarm when the "
        f"{'lower end' if config.on == 'lower' else 'chance'} is at or below |",
        "|---|---|---|---|",
        *(f"| {k} | {c} | {q} ({_edges(post, j)}) | "
          + (f"{t:.3f} |" if served else "not served |")
          for j, (k, c, q, t, served) in enumerate(zip(
              ks, calibrators, bins, thresholds, post.alarm.served or [True] * len(ks),
              strict=False))),
        "",
        f"- Bounds: the valid method (episodes as the independent draws), alpha {alpha}, fitted "
        "on val alone. A single run's bounds are one draw of val: `benchmarks/coverage.py "
        "--draws 40` audits the guarantee over repeated draws.",
        (f"- Alarm: thresholds chosen on cal for a false-positive rate at most "
         f"{config.max_fpr}" if config.max_fpr is not None else
         f"- Alarm: one threshold for every horizon, chosen on cal's incident-free "
         f"episodes so that at most {config.interrupted_runs} of incident-free drives like "
         "them see an alarm (split conformal over episodes; it assumes exchangeable "
         "drives)" + ("" if config.interrupted_confidence is None else
                      f", with probability {config.interrupted_confidence} over the draw of "
                      "cal (training-conditional)")
         + ("" if config.alarm_horizons is None else
                      f", served at k = {', '.join(map(str, config.alarm_horizons))}")
         + ("" if config.debounce is None else
            f", raised after {config.debounce[0]} of {config.debounce[1]} steps and cleared "
            f"after {config.clear_after}") if config.interrupted_runs is not None else
         f"- Alarm: at the label threshold {post.threshold} (no `monitor.max_fpr` was set)")
        + f"; when the frames look shifted: `{config.when_shifted}`.",
        f"- In the loop: normalisation adaptation `{config.adapt}`, MEMO `{config.memo}`.",
    ]
    domain, shift = post.domain, post.shift
    lines += ["", "## Where it is valid", ""]
    if domain is not None and domain.fitted:
        acts = ", ".join(f"[{lo:.2f}, {hi:.2f}]" for lo, hi in
                         zip(domain.action_low, domain.action_high, strict=True))
        sharp = ""
        if domain.judges_blur:
            n = domain.blur_admitted
            why = f"blur up to severity {n} admitted: read as well as sharp frames on cal" \
                if n else "no blur admitted: blurred cal frames are read worse than sharp"
            if domain.blur_admitted_adapted != n:
                why += f"; adapting its normalisation, up to severity " \
                    f"{domain.blur_admitted_adapted} (at least " \
                    f"{_sharpness(domain.sharpness_low_adapted)})"
            sharp = f", frame sharpness at least {_sharpness(domain.sharpness_low)} ({why})"
        lines.append(f"- Actions per dimension in {acts}, mean frame intensity in "
                     f"[{domain.intensity[0]:.3f}, {domain.intensity[1]:.3f}]{sharp} (the "
                     "training data, with a margin): outside, the answer is an alarm with "
                     "`out_of_domain` set, never a confident safe.")
        if domain.judges_features:
            lines.append(f"- A frame it cannot judge is outside: grey std below "
                         f"{domain.contrast_low:.4f} or no edges along a direction every "
                         f"training frame had them in (featureless), less than "
                         f"{domain.structure_low:.3f} of its contrast left in 8 x 8 blocks "
                         f"(noise), or more than {domain.still_max} identical frames in a row "
                         "(a frozen camera).")
    if shift is not None and shift.fitted:
        lines.append(f"- Shift score (Mahalanobis distance of a frame's latent from the cal "
                     f"frames'): above {shift.threshold:.2f}, the cal frames' "
                     f"{shift.quantile:.0%} quantile, the frame is flagged `shifted`.")
    mount = post.mount
    if mount is not None and mount.fitted:
        last = mount.thresholds[-1]
        first = next((mount.min_frames * 2 ** i for i in range(mount.stages)
                      if mount.judged(i)[0]), None)
        side = f"sideways from {first} frames on" if first else "never sideways"
        lines.append(
            f"- Camera mount (`monitor.mount: {config.mount}`): the deployment's running mean "
            f"frame is aligned with training's every {mount.every} frames from its "
            f"{mount.min_frames}th"
            + (f", the ground let slide about row {mount.pivot:.0f} (a car off its line is no "
               "move)" if mount.pivot is not None else "")
            + (f", a roll taken in the camera's pixels (its picture squeezed "
               f"{mount.aspect:.2f}:1 into the frame)" if mount.aspect != 1.0 else "")
            + (f", each frame joining the mean once {mount.lag} more frames of its drive "
               "follow (a drive's last frames, a departure when it fails, never do)"
               if mount.lag else "")
            + "; a move beyond clean cal deployments' (at most "
            f"{last[0]:.1f} px sideways, {last[1]:.1f} px up or down and {last[2]:.1f} deg "
            f"of roll once settled; judged {side}) is "
            + ("undone before the encoder, and one beyond the search is an alarm."
               if config.mount == "adapt" else
               "an alarm that names the move." if config.mount == "detect" else
               "not acted on (`off`)."))
    return "\n".join(lines) + "\n"


def _widest(post) -> str:
    """", whose widest bin spans 0.xx of P(safe)" (what the interval's "on average" covers),
    or nothing without bounds."""
    if not post.bounds:
        return ""
    widest = max(float(np.diff(b.edges).max()) for b in post.bounds)
    return f", whose widest bin spans {widest:.2f} of P(safe)"


def _edges(post, j: int) -> str:
    """The deployed bins' edges of horizon column ``j`` ("–" without bounds)."""
    bounds = post.bounds
    if not bounds:
        return "–"
    return ", ".join(f"{e:.2f}" for e in bounds[j].edges)
