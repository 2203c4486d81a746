"""Attribute the device time of ``act_profile.py``'s trace to model scopes, using the optimised HLO it dumped.

    python3 benchmarks/act_profile.py --parts new --dump-dir out/profile        # on the GPU machine
    python benchmarks/attribute_kernels.py out/profile                          # anywhere, no GPU needed

XLA names each generated kernel after its HLO fusion (``loop_select_fusion_30`` is ``%loop_select_fusion.30``),
whose ``op_name`` metadata holds the Flax scope and the pass (``jvp(ACT)/encoder/layers_0/self_attn/...`` forward,
``transpose(jvp(ACT))/...`` backward). Library kernels (cuDNN convolutions, cuBLAS GEMMs) carry no HLO name and
are reported by class. Prints one JSON line: ms per step by (pass, scope) and by class, and the kernels that
could not be matched.
"""

from __future__ import annotations

import argparse
import gzip
import json
import re
import sys
from collections import defaultdict
from pathlib import Path

_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%([\w.\-]+)\s*=.*?op_name=\"([^\"]*)\"")


def hlo_op_names(hlo_text: str) -> dict[str, str]:
    """{instruction name with '.' as '_': op_name metadata} for every instruction that has one."""
    names = {}
    for line in hlo_text.splitlines():
        match = _INSTRUCTION.match(line)
        if match:
            names.setdefault(match.group(1).replace(".", "_").replace("-", "_"), match.group(2))
    return names


def scope_of(op_name: str, depth: int = 3) -> tuple[str, str]:
    """(pass, scope) of an op_name: pass is forward / backward / step (optimizer, casts, clipping)."""
    body = re.sub(r"^jit\([^)]*\)/", "", op_name)
    pass_ = "backward" if "transpose(" in body else "forward" if "jvp(" in body else "step"
    parts = [p for p in re.split(r"[/()]", body) if p and p not in ("jvp", "transpose", "ACT", "vmap", "jit")]
    modules = [p for p in parts if re.match(r"^(backbone|encoder|decoder|vae_encoder|layer\d_\d|layers_\d+|self_attn|"
                                            r"multihead_attn|ffn|norm\d?|conv\d|downsample\w*|bn\d|"
                                            r"\w*_proj\w*|\w*embed\w*|out|query|key|value)$", p)]
    return pass_, "/".join(modules[:depth]) or (parts[-1] if parts else "?")


def kernel_class(name: str) -> str:
    lower = name.lower()
    if any(k in lower for k in ("xmma", "cudnn", "implicit", "dgrad", "wgrad", "fprop", "conv")):
        return "conv_cudnn"
    if any(k in lower for k in ("gemm", "cutlass", "nvjet", "cublas")):
        return "gemm_library"
    return "other"


def attribute(hlo_text: str, kernels: list, depth: int = 3) -> dict:
    names = hlo_op_names(hlo_text)
    by_scope: dict[str, float] = defaultdict(float)
    by_class: dict[str, float] = defaultdict(float)
    unmatched = []
    for name, ms, _count in kernels:
        key = name.replace(".", "_").replace("-", "_")
        if key in names:
            pass_, scope = scope_of(names[key], depth)
            by_scope[f"{pass_} {scope}"] += ms
            by_class["xla_fusion"] += ms
        else:
            by_class[kernel_class(name)] += ms
            unmatched.append([name[:100], ms])
    order = lambda d: dict(sorted(((k, round(v, 4)) for k, v in d.items()), key=lambda kv: -kv[1]))  # noqa: E731
    return {"benchmark": "act_step_attribution", "ms_per_step_total": round(sum(k[1] for k in kernels), 4),
            "ms_per_step_by_class": order(by_class), "xla_fusions_ms_by_scope": order(by_scope),
            "unmatched_top": sorted(unmatched, key=lambda x: -x[1])[:20]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dump_dir", help="the --dump-dir of act_profile.py")
    parser.add_argument("--part", default="new")
    parser.add_argument("--depth", type=int, default=3, help="scope components kept (backbone/layer1_0/conv1)")
    args = parser.parse_args(argv)
    folder = Path(args.dump_dir)
    hlo_path, kernels_path = folder / f"act_step_{args.part}.hlo.txt.gz", folder / "act_step_kernels.json"
    for path in (hlo_path, kernels_path):
        if not path.is_file():
            raise SystemExit(f"attribute_kernels: {path} not found (run act_profile.py --dump-dir {folder})")
    with gzip.open(hlo_path, "rt") as f:
        hlo_text = f.read()
    print(json.dumps(attribute(hlo_text, json.loads(kernels_path.read_text()), args.depth)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
