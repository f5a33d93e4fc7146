"""Light AOVs co-denoised with a pass (``--light-aov``, ``[defaults] light_aovs``).

A light AOV (diffuse/glossy direct and indirect, transmission, light groups, ...) is denoised
with its main pass's weights: stage 2b's acceptance, stage 3's blend weights and stage 4's NLM
weights are computed once, from the main pass (its "weighting channels") and the guides, and
applied to each AOV channel. The operator is then linear in the AOVs: if AOV C = A + B, the
denoised C is the denoised A plus the denoised B (float32 rounding), and AOVs that add up to the
beauty still add up to it after denoising (docs/light_aovs.md, tests/test_light_aovs.py).

On the device an AOV's channels are appended after its pass's channels in the pass's ring slot
and gathered window (the gather is channel-agnostic: each path is traced once); each AOV
channel follows the main channel of the same name (R, G, B): ``PassPlan.aov_map``.

This module resolves the names (globs too) against the first frame, refuses what cannot be
co-denoised (exit 2, one line), and checks every frame's header before anything is written.
"""
from __future__ import annotations

import fnmatch
from dataclasses import dataclass

from quieten import channels as chan
from quieten import exr
from quieten.errors import BadInputError
from quieten.recognition import base_name
from quieten.settings import stage4

# Layers that are not light (their values do not add up to the beauty), by the normalised base
# name (quieten.recognition.base_name): depth, normals, ids, vectors, positions, albedo / colour
# passes, UV, coverage. Naming one as a light AOV is an error.
_NON_ADDITIVE_WORDS = ("depth", "normal", "vector", "velocity", "motion", "pref", "position",
                       "albedo", "color", "colour", "crypto", "index", "alpha", "mist",
                       "coverage", "pworld", "nworld", "objectid", "materialid", "renderid",
                       "denoising", "shadowcatcher", "ambientocclusion")
_NON_ADDITIVE_EXACT = ("z", "p", "n", "id", "uv", "ao", "mv", "fwd", "forward", "rest", "prest",
                       "dpdtime")


def non_additive(layer: str) -> str | None:
    """Why ``layer`` is not a light pass (its base name says depth, normal, id, ...), or None."""
    n = base_name(layer)
    if n in _NON_ADDITIVE_EXACT:
        return n
    return next((w for w in _NON_ADDITIVE_WORDS if w in n), None)


@dataclass
class LightAov:
    """One co-denoised layer: its name, the channels denoised (alpha is coverage and passes
    through), and for each of them the index of the main pass's channel it follows."""
    name: str
    channels: list[str]
    map: list[int]


def _components(chs: list[str]) -> list[str]:
    return [chan.split_channel(c)[1] for c in chs]


def _layer_channels(image, layer: str) -> list[str]:
    """The channels of ``layer`` that are denoised (as a --pass: alpha dropped; UINT refused)."""
    part, chs = image.locate(layer)
    if len(chs) == 4 and chs[3].rsplit(".", 1)[-1] in ("A", "a"):
        chs = chs[:3]
    uint = [c for c in chs if part.channel_types.get(c) == exr.OpenEXR.UINT]
    if uint:
        raise BadInputError(f"{image.path}: light AOV {layer!r} has UINT channel(s) "
                            f"{', '.join(map(repr, uint))} (ids or masks, not light): it cannot "
                            "be co-denoised")
    return chs


def expand(patterns: list[str], image, exclude: set[str]) -> list[str]:
    """The layer names ``patterns`` name in ``image``: a name as --pass takes it, or a glob
    (``*``, ``?``, ``[...]``) over the frame's layer names (sorted, in file order of the
    patterns); a glob that matches nothing, or a name twice, is an error."""
    names = list(image.layers())
    out: list[str] = []
    for pat in patterns:
        if any(ch in pat for ch in "*?["):
            hits = [n for n in names if fnmatch.fnmatchcase(n, pat) and n not in exclude]
            if not hits:
                raise BadInputError(f"{image.path}: --light-aov {pat!r} matches no layer; layers: "
                                    f"{', '.join(map(repr, names))}")
            out += [n for n in hits if n not in out]
        else:
            if pat in out:
                raise BadInputError(f"--light-aov {pat!r} is given twice")
            out.append(pat)
    return out


def resolve(settings, image, passes) -> None:
    """Attach the light AOVs of ``settings.light_aovs`` to the first (main) pass of ``passes``
    (quieten.shot.plan.PassPlan, its ``channels`` extended), from the first frame ``image``.
    ``BadInputError`` (exit 2, one line) for what cannot be co-denoised."""
    if not settings.light_aovs:
        return
    if settings.rules != "normal":
        raise BadInputError("--light-aov needs the normal rules: the author's rules "
                            "(--rules goddard) reproduce his program, which has no light AOVs")
    if stage4(settings) == "goddard":
        raise BadInputError("--light-aov needs stage 4's NLM filter (the default) or "
                            "--no-spatial: --spatial goddard weighs each channel on its own, "
                            "which would not keep the AOVs composable")
    main = passes[0]
    named = {p.name for p in passes}
    layers = expand(list(settings.light_aovs), image, named)
    comps = _components(main.channels)
    main_part = image.locate(main.name)[0]
    aovs = []
    for name in layers:
        if name in named:
            raise BadInputError(f"--light-aov {name!r} is also a --pass: a layer is either "
                                "denoised on its own or co-denoised with the main pass")
        why = non_additive(name)
        if why is not None:
            raise BadInputError(f"{image.path}: --light-aov {name!r} is not a light pass (its name "
                                f"says {why!r}: depth, normals, ids, vectors, positions and "
                                "albedo do not add up to the beauty); name light passes only")
        chs = _layer_channels(image, name)
        every = [c for c in image.layers().get(name, chs) if c not in chs
                 and chan.split_channel(c)[1] not in ("A", "a")]
        theirs = _components(chs + every)
        if sorted(theirs) != sorted(comps) or len(set(theirs)) != len(theirs):
            raise BadInputError(
                f"{image.path}: light AOV {name!r} has channels {','.join(theirs)}, the main pass "
                f"{main.name!r} {','.join(comps)}: each AOV channel follows the main channel of "
                "its name, so they must be the same")
        part = image.locate(name)[0]
        if part.data_window != main_part.data_window:
            raise BadInputError(
                f"{image.path}: light AOV {name!r} has data window {part.data_window}, the main "
                f"pass {main.name!r} {main_part.data_window}: they must be the same size")
        order = [comps.index(c) for c in theirs]
        aovs.append(LightAov(name, chs, order))
    if any(c in main.channels for a in aovs for c in a.channels):
        raise BadInputError("a light AOV shares channels with its main pass")
    main.aovs = aovs
    main.channels = list(main.channels) + [c for a in aovs for c in a.channels]


def check_frame(head, p, first_path) -> None:
    """Each of pass ``p``'s light AOVs is in frame ``head`` (headers), with the main pass's data
    window and the channels it had in the first frame; else ``BadInputError`` before any frame
    is written."""
    if not getattr(p, "aovs", None):
        return
    try:
        main_window = head.locate(p.name)[0].data_window
    except BadInputError:
        return  # an absent pass is reported when the frame is read
    for a in p.aovs:
        try:
            part, chs = head.locate(a.name)
        except BadInputError:
            raise BadInputError(f"{head.path}: light AOV {a.name!r} is missing (it is in "
                                f"{first_path}): every frame must have it") from None
        if part.data_window != main_window:
            raise BadInputError(f"{head.path}: light AOV {a.name!r} has data window "
                                f"{part.data_window}, the pass {p.name!r} {main_window}")
        if not set(a.channels) <= set(chs):
            raise BadInputError(f"{head.path}: light AOV {a.name!r} has channels "
                                f"{','.join(_components(chs))}, not "
                                f"{','.join(_components(a.channels))} as in {first_path}")


def proposals(found) -> list[str]:
    """The light passes ``quieten.recognition.recognise`` found that can be co-denoised with the
    beauty (config --init's proposal): those classed light, RGB, not non-additive."""
    return [n for n, chs, kind in found.denoise if kind == "light" and non_additive(n) is None
            and sorted(_components(chs[:3])) == ["B", "G", "R"]]

