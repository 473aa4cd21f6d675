"""Opens a checkpoint's model.safetensors as a Python user would and checks it against the
f32 master weights of its train state: every tensor bf16, PyTorch names and layouts, values
equal to the master weights rounded to bf16 (round-to-nearest-even).

    python3 tests/python/check_model_safetensors.py runs/x/checkpoints/step_00000010
"""
import json
import struct
import sys

import numpy as np
from safetensors import safe_open


def raw_tensors(path):
    """name -> (dtype, shape, bytes), read straight from the file format."""
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        data = f.read()
    meta = header.pop("__metadata__", {})
    out = {k: (v["dtype"], v["shape"], data[v["data_offsets"][0]:v["data_offsets"][1]]) for k, v in header.items()}
    return out, meta


def bf16_bits(x):
    u = x.astype(np.float32).view(np.uint32).astype(np.uint64)
    return ((u + 0x7FFF + ((u >> 16) & 1)) >> 16).astype(np.uint16)


def pytorch_name(spec):
    path, module = spec["path"], spec["module"]
    if module in ("LayerNorm", "GroupNorm"):
        path = path.replace(".gamma", ".weight").replace(".beta", ".bias")
    return path


def main(ckpt):
    model = f"{ckpt}/model.safetensors"
    with safe_open(model, framework="numpy") as f:  # the library a Python user opens it with
        names = set(f.keys())
        dtypes = {k: f.get_slice(k).get_dtype() for k in names}
        shapes = {k: list(f.get_slice(k).get_shape()) for k in names}
    assert all(d == "BF16" for d in dtypes.values()), {k: d for k, d in dtypes.items() if d != "BF16"}
    tensors, meta = raw_tensors(model)
    assert meta.get("stage") in ("tokenizer", "transformer"), meta

    state, state_meta = raw_tensors(f"{ckpt}/train_state.safetensors")
    info = json.loads(state_meta["meta"])
    master = np.frombuffer(state["master"][2], dtype="<f4")
    expected = set()
    for spec in info["layout"]["params"]:
        name = pytorch_name(spec)
        expected.add(name)
        assert name in names, f"{name} missing from model.safetensors"
        n = int(np.prod(spec["shape"]))
        value = master[spec["offset"]:spec["offset"] + n].reshape(spec["shape"])
        if spec["module"] == "Linear" and name.endswith(".weight"):
            value = value.T  # burn stores [in, out]; PyTorch's nn.Linear is [out, in]
        assert shapes[name] == list(value.shape), f"{name}: {shapes[name]} != {list(value.shape)}"
        got = np.frombuffer(tensors[name][2], dtype="<u2").reshape(value.shape)
        want = bf16_bits(np.ascontiguousarray(value))
        assert (got == want).all(), f"{name}: {int((got != want).sum())} values differ from bf16(master)"
    assert names == expected, f"unexpected tensors: {sorted(names - expected)[:5]}"
    print(f"ok: {len(names)} bf16 tensors match the f32 master weights")


if __name__ == "__main__":
    main(sys.argv[1])
