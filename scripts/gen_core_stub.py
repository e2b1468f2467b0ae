"""Writes the type stub ``python/dgfusion/_core.pyi`` of the compiled ``dgfusion._core``.

One source for each part of a stub entry: the argument names, their order and defaults
come from the bindings' signatures (pyo3's ``__text_signature__``), the docstrings from
their ``///`` comments (``__doc__``), and the Python types, which the bindings do not
carry, from ``SECTIONS`` below. A function of the module without an entry here, or an
entry whose arguments differ from the function's, stops the generator.

    python scripts/gen_core_stub.py          # rewrite the stub
    python scripts/gen_core_stub.py --check  # exit 1 (with a diff) when it is out of date

tests/ops/test_core_stub.py runs the check.
"""

from __future__ import annotations

import argparse
import difflib
import inspect
import sys
from collections.abc import Callable
from pathlib import Path

from dgfusion import _core

STUB = Path(__file__).resolve().parents[1] / "python" / "dgfusion" / "_core.pyi"
LINE = 120

F32, F64, I32, I64 = (f"npt.NDArray[np.{t}]" for t in ("float32", "float64", "int32", "int64"))


def types(returns: str, **arguments: str) -> dict[str, str]:
    """The annotations of one function: ``arguments`` in any order, ``"return"`` last."""
    return {**arguments, "return": returns}


def scatter_types() -> dict[str, dict[str, str]]:
    """The four-neighbour scatter, bound once per element type (``_f32``, ``_f64``)."""
    reals = {"f32": F32, "f64": F64}
    inputs = {suffix: dict(rows=F64, cols=F64, features=real, weights=real) for suffix, real in reals.items()}
    forward = {f"four_neighbour_scatter_{s}": types(r, bev=r, **inputs[s]) for s, r in reals.items()}
    backward = {f"four_neighbour_scatter_backward_{s}": types(f"tuple[{r}, {r}]", grad_out=r, **inputs[s]) for s, r in reals.items()}
    return forward | backward


# Section title -> {function: annotations}, in the stub's order.
SECTIONS: dict[str, dict[str, dict[str, str]]] = {
    "LiDAR depth images": {
        "points_to_depth_maps": types(F32, points=F32, lidar2image=F32, image_size="list[int]"),
        "_panic_probe": types("None", in_pool="bool"),
    },
    "geometry (voxelisation, rotated IoU, NMS, thread pool)": {
        "voxelize": types(
            f"tuple[{F32}, {I32}, {I32}]",
            points=F32,
            voxel_size="list[float]",
            point_cloud_range="list[float]",
            max_points_per_voxel="int",
            max_voxels="int",
        ),
        "dynamic_voxelize": types(I32, points=F32, voxel_size="list[float]", point_cloud_range="list[float]"),
        "boxes_iou_bev": types(F32, boxes_a=F32, boxes_b=F32),
        "boxes_iou_3d": types(F32, boxes_a=F32, boxes_b=F32),
        "boxes_iou_bev_aligned": types(F32, boxes_a=F32, boxes_b=F32),
        "nms_bev": types(
            I64, boxes=F32, scores=F32, iou_threshold="float", pre_max_size="int | None", post_max_size="int | None"
        ),
        "circle_nms": types(I64, centers=F32, scores=F32, min_distance="float", post_max_size="int | None"),
        "set_num_threads": types("None", n="int"),
        "get_num_threads": types("int"),
    },
    "SIMD path (see dgfusion.ops.simd)": {
        "simd_path": types("str"),
        "simd_paths": types("list[str]"),
        "simd_kernels": types("list[tuple[str, str | None]]"),
    },
    "instance (heatmap peaks, DIPM matching, four-neighbour scatter)": {
        "heatmap_peaks": types(f"tuple[{F32}, {I64}, {I64}]", heat=F32, groups="list[int]", kernel="int", k="int", min_logit="float"),
        "bilinear_sample": types(F32, bev=F32, channels_last="bool", rows=F64, cols=F64),
        "match_instances": types(
            f"tuple[{I64}, {F32}, {I64}, {F32}, {I64}, {F32}]",
            lidar_boxes=F32,
            camera_boxes=F32,
            lidar_features=F32,
            camera_features=F32,
            lidar_labels=I64,
            camera_labels=I64,
            iou_threshold="float",
            grouping="str | list[int]",
        ),
        "four_neighbour_cell_plan": types(I64, rows=F64, cols=F64, height="int", width="int"),
        **scatter_types(),
    },
}

HEADER = '''"""Type stubs of the compiled extension ``dgfusion._core`` (use the wrappers in ``dgfusion.ops``).

Arrays are C-contiguous numpy arrays of the dtype shown; the wrappers convert and validate.
Written by scripts/gen_core_stub.py from the bindings: edit those (or its type table), not this file.
"""

import numpy as np
import numpy.typing as npt

__version__: str
'''


def functions(module) -> dict[str, Callable]:
    """The module's functions, by name."""
    return {name: f for name, f in vars(module).items() if callable(f)}


def arguments(name: str, function: Callable, annotations: dict[str, str]) -> list[str]:
    """``name: type = default`` of each argument, from the binding's signature."""
    params = inspect.signature(function).parameters
    if set(annotations) - {"return"} != set(params):
        raise SystemExit(f"{name}: the binding's arguments {list(params)} differ from the table's {list(annotations)[:-1]}")
    out = []
    for p in params.values():
        if p.kind is not inspect.Parameter.POSITIONAL_OR_KEYWORD:
            raise SystemExit(f"{name}: argument {p.name} is {p.kind.description}; the generator writes only plain ones")
        default = "" if p.default is inspect.Parameter.empty else f" = {p.default!r}"
        out.append(f"{p.name}: {annotations[p.name]}{default}")
    return out


def split_subscript(annotation: str) -> list[str] | None:
    """The lines of ``outer[a, b, ...]`` with one element a line, or None when it has no subscript."""
    head, bracket, rest = annotation.partition("[")
    if not bracket or not rest.endswith("]"):
        return None
    items, depth, start = [], 0, 0
    for i, ch in enumerate(rest[:-1]):
        depth += {"[": 1, "]": -1}.get(ch, 0)
        if ch == "," and depth == 0:
            items.append(rest[start:i].strip())
            start = i + 1
    items.append(rest[start:-1].strip())
    return [f"{head}["] + [f"    {item}," for item in items] + ["]"]


def definition(name: str, args: list[str], returns: str, doc: str | None) -> str:
    """The ``def`` of one function, wrapped at ``LINE`` columns in black's style."""
    body = "" if doc is None else "\n" + "\n".join(f"    {line}" if line else "" for line in f'"""{doc}"""'.split("\n"))
    tail = ":" + (" ..." if doc is None else "")
    one = f"def {name}({', '.join(args)}) -> {returns}{tail}"
    if len(one) <= LINE:
        return one + body
    close = f") -> {returns}{tail}"
    inner = "    " + ", ".join(args)
    if len(inner) <= LINE and len(close) <= LINE:
        return f"def {name}(\n{inner}\n{close}{body}"
    lines = [f"def {name}("] + [f"    {a}," for a in args]
    ret = split_subscript(returns) if len(close) > LINE else None
    if ret is None:
        lines.append(close)
    else:
        lines += [f") -> {ret[0]}", *ret[1:-1], f"{ret[-1]}{tail}"]
    return "\n".join(lines) + body


def render(module) -> str:
    """The stub's text for ``module`` (the compiled ``dgfusion._core``)."""
    bound = functions(module)
    listed = {name for section in SECTIONS.values() for name in section}
    if missing := sorted(set(bound) - listed):
        raise SystemExit(f"no types for {missing}: add them to SECTIONS in {__file__}")
    if stale := sorted(listed - set(bound)):
        raise SystemExit(f"SECTIONS lists {stale}, which dgfusion._core does not have")
    parts = [HEADER]
    for title, table in SECTIONS.items():
        # As black lays out stubs: a blank line after a function with a docstring only.
        defs = [definition(n, arguments(n, bound[n], t), t["return"], bound[n].__doc__) for n, t in table.items()]
        gaps = ["\n\n" if bound[n].__doc__ else "\n" for n in table]
        parts.append(f"# --- {title} ---\n\n" + "".join(d + gap for d, gap in zip(defs, gaps)).rstrip("\n") + "\n")
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 with a diff when the committed stub is out of date")
    check = parser.parse_args(argv).check
    text = render(_core)
    if not check:
        STUB.write_text(text)
        return 0
    old = STUB.read_text()
    if old == text:
        return 0
    sys.stdout.writelines(difflib.unified_diff(old.splitlines(True), text.splitlines(True), str(STUB), "generated"))
    print(f"\n{STUB} is out of date: run python scripts/{Path(__file__).name}", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
