#!/usr/bin/env python3
"""PyTorch reference of the defgrasp-nn DefGraspNets model (Encode-Process-Decode GNN).

Written independently of the Rust code, in the plain form of MeshGraphNets / the authors'
code: edge MLPs take the concatenation [h_s, h_r, e], sums over receivers with index_add.
Parameter names are the Rust ones (encoder.node.linear_0.weight, ...), so weights move between
the two as safetensors files (read and written here with numpy; the format is a little-endian
u64 header length, a JSON header, then the raw tensors).

Modes:
  golden OUT_DIR     writes golden fixtures (model directories + graph inputs + expected outputs)
  bench GRAPH_FILE   times forward and train step (forward + backward + Adam) of the paper
                     configuration on the normalised features in GRAPH_FILE; prints one JSON line

Run with the project's venv and OMP_WAIT_POLICY=PASSIVE, see README.md beside this file.
"""
import json
import struct
import sys
import time

import numpy as np
import torch
from torch import nn

# ---------------------------------------------------------------------------- safetensors

_DT = {"F32": np.float32, "F64": np.float64, "I64": np.int64, "BOOL": np.bool_, "BF16": None}
_DT_NAME = {np.dtype(np.float32): "F32", np.dtype(np.float64): "F64", np.dtype(np.int64): "I64", np.dtype(np.bool_): "BOOL"}


def save_safetensors(path, tensors):
    header, blobs, off = {}, [], 0
    for name in sorted(tensors):
        a = np.ascontiguousarray(tensors[name].detach().cpu().numpy() if torch.is_tensor(tensors[name]) else tensors[name])
        b = a.tobytes()
        header[name] = {"dtype": _DT_NAME[a.dtype], "shape": list(a.shape), "data_offsets": [off, off + len(b)]}
        blobs.append(b)
        off += len(b)
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for b in blobs:
            f.write(b)


def load_safetensors(path):
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        data = f.read()
    out = {}
    for name, v in header.items():
        if name == "__metadata__":
            continue
        s, e = v["data_offsets"]
        a = np.frombuffer(data[s:e], dtype=_DT[v["dtype"]]).reshape(v["shape"])
        out[name] = torch.from_numpy(a.copy())
    return out


# ---------------------------------------------------------------------------- features

def edge_geometry(pos, s, r):
    d = pos[s] - pos[r]
    return torch.cat([d, torch.sqrt((d * d).sum(1, keepdim=True) + 1e-20)], 1)


def features(g, pos, force, cfg):
    """g: dict of one graph (node_type (N,), direction (N,3), mesh_edges (Em,2) undirected,
    contact_edges (Ec,2) undirected, modulus float, n_object int); force: float (N)."""
    fc = cfg["features"]
    n_contact = max(len(g["contact_edges"]), 1)
    fval = force / n_contact if fc["force_per_contact_edge"] else force
    n = pos.shape[0]
    node = [torch.nn.functional.one_hot(g["node_type"], 3).float(), pos, g["direction"]]
    if fc["force_placement"] == "all_nodes":
        node.append(torch.full((n, 1), float(fval)))
    me = g["mesh_edges"]
    ms, mr = torch.stack([me[:, 0], me[:, 1]], 1).reshape(-1), torch.stack([me[:, 1], me[:, 0]], 1).reshape(-1)
    ce = g["contact_edges"]
    cs, cr = torch.stack([ce[:, 0], ce[:, 1]], 1).reshape(-1), torch.stack([ce[:, 1], ce[:, 0]], 1).reshape(-1)
    e_val = float(np.log10(g["modulus"])) if fc["log_modulus"] else float(g["modulus"])
    is_obj = ((ms < g["n_object"]) & (mr < g["n_object"])).float().unsqueeze(1)
    mesh = torch.cat([edge_geometry(pos, ms, mr), is_obj * e_val], 1)
    contact = [edge_geometry(pos, cs, cr)]
    if fc["force_placement"] == "contact_edges":
        contact.append(torch.full((cs.shape[0], 1), float(fval)))
    return torch.cat(node, 1), mesh, torch.cat(contact, 1), (ms, mr, cs, cr)


# ---------------------------------------------------------------------------- model

class Mlp(nn.Module):
    def __init__(self, d_in, hidden, hidden_layers, d_out, layer_norm):
        super().__init__()
        d = d_in
        for i in range(hidden_layers):
            setattr(self, f"linear_{i}", nn.Linear(d, hidden))
            d = hidden
        setattr(self, f"linear_{hidden_layers}", nn.Linear(d, d_out))
        self.n = hidden_layers + 1
        if layer_norm:
            self.layer_norm = nn.LayerNorm(d_out)
        self.ln = layer_norm

    def forward(self, x):
        for i in range(self.n):
            x = getattr(self, f"linear_{i}")(x)
            if i < self.n - 1:
                x = torch.relu(x)
        return self.layer_norm(x) if self.ln else x


class Block(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        L, hl, ln = cfg["latent"], cfg["mlp_hidden_layers"], cfg["layer_norm"]
        if cfg["shared_edge_mlp"]:
            self.edge = Mlp(3 * L, L, hl, L, ln)
        else:
            self.mesh_edge = Mlp(3 * L, L, hl, L, ln)
            self.contact_edge = Mlp(3 * L, L, hl, L, ln)
        self.node = Mlp(3 * L, L, hl, L, ln)
        self.shared_edge = cfg["shared_edge_mlp"]

    def forward(self, h, em, ec, idx):
        ms, mr, cs, cr = idx
        f_m = self.edge if self.shared_edge else self.mesh_edge
        f_c = self.edge if self.shared_edge else self.contact_edge
        dm = f_m(torch.cat([h[ms], h[mr], em], 1))
        dc = f_c(torch.cat([h[cs], h[cr], ec], 1))
        agg_m = torch.zeros_like(h).index_add(0, mr, dm)
        agg_c = torch.zeros_like(h).index_add(0, cr, dc)
        dh = self.node(torch.cat([h, agg_m, agg_c], 1))
        return h + dh, em + dm, ec + dc


def n_outputs(cfg):
    return {"both": 4, "stress_only": 1, "displacement_only": 3}[cfg["heads"]]


def head_columns(cfg):
    return {"both": [0, 1, 2, 3], "stress_only": [0], "displacement_only": [1, 2, 3]}[cfg["heads"]]


class Encoder(nn.Module):
    def __init__(self, cfg, dn, dm, dc):
        super().__init__()
        L, hl, ln = cfg["latent"], cfg["mlp_hidden_layers"], cfg["layer_norm"]
        self.node = Mlp(dn, L, hl, L, ln)
        self.mesh_edge = Mlp(dm, L, hl, L, ln)
        self.contact_edge = Mlp(dc, L, hl, L, ln)


class Processor(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        nb = min(cfg["blocks"], 1) if cfg["shared_blocks"] else cfg["blocks"]
        for k in range(nb):
            setattr(self, f"block_{k}", Block(cfg))
        self.nb = nb


class Net(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        fc = cfg["features"]
        dn = 9 + (fc["force_placement"] == "all_nodes")
        dc = 4 + (fc["force_placement"] == "contact_edges")
        self.encoder = Encoder(cfg, dn, 5, dc)
        self.processor = Processor(cfg)
        self.decoder = Mlp(cfg["latent"], cfg["latent"], cfg["mlp_hidden_layers"], n_outputs(cfg), False)
        self.cfg = cfg

    def forward(self, node, mesh, contact, idx, out_index):
        h = self.encoder.node(node)
        em = self.encoder.mesh_edge(mesh)
        ec = self.encoder.contact_edge(contact)
        for k in range(self.cfg["blocks"]):
            b = getattr(self.processor, "block_0" if self.cfg["shared_blocks"] else f"block_{k}")
            h, em, ec = b(h, em, ec, idx)
        return self.decoder(h[out_index])


def normalize(x, norms, key):
    return (x - norms[f"{key}.mean"]) / norms[f"{key}.std"]


def predict(net, norms, g, pos, force):
    """Normalised outputs (No, k) and SI predictions (stress (No,), displacement (No, 3))."""
    cfg = net.cfg
    node, mesh, contact, idx = features(g, pos, force, cfg)
    out = net(normalize(node, norms, "node"), normalize(mesh, norms, "mesh_edge"), normalize(contact, norms, "contact_edge"), idx,
              torch.arange(g["n_object"]))
    cols = torch.tensor(head_columns(cfg))
    y = out * norms["output.std"][cols] + norms["output.mean"][cols]
    no = g["n_object"]
    nan = float("nan")
    if cfg["heads"] == "both":
        s, d = y[:, 0], y[:, 1:4]
    elif cfg["heads"] == "stress_only":
        s, d = y[:, 0], torch.full((no, 3), nan)
    else:
        s, d = torch.full((no,), nan), y
    s = torch.relu(10.0 ** s - 1.0) if cfg["log_stress"] else torch.relu(s)
    return out, s, d, (node, mesh, contact)


def loss_fn(out, targets_norm):
    return ((out - targets_norm) ** 2).sum(1).mean()


def normalized_targets(cfg, norms, t):
    if cfg["log_stress"]:
        t = torch.cat([torch.log10(t[:, :1].clamp_min(0) + 1), t[:, 1:]], 1)
    t = (t - norms["output.mean"]) / norms["output.std"]
    return t[:, head_columns(cfg)]


# ---------------------------------------------------------------------------- golden fixtures

def base_config():
    return {"latent": 16, "blocks": 3, "mlp_hidden_layers": 2, "shared_blocks": False, "shared_edge_mlp": False,
            "layer_norm": True, "heads": "both", "log_stress": True, "noise_std": 0.0,
            "features": {"force_placement": "contact_edges", "force_per_contact_edge": True, "log_modulus": False}}


def golden_graph(rng):
    # 3 x 2 x 2 grid of object nodes (spacing 1 cm), node 5 and 6 interior by declaration, plus
    # two 2 x 2 pads of gripper nodes on either side in y
    obj = [[0.01 * i, 0.01 * j - 0.005, 0.01 * k] for i in range(3) for j in range(2) for k in range(2)]
    no = len(obj)
    grip = [[0.01 * i, s * 0.0075, 0.01 * k] for s in (1, -1) for i in (0.5, 1.5) for k in (0, 1)]
    pos = np.array(obj + grip) + rng.normal(0, 1e-3, (no + len(grip), 3))
    node_type = [1] * no + [0] * len(grip)
    node_type[5] = 2
    node_type[6] = 2
    direction = np.zeros((len(pos), 3))
    direction[no:no + 4, 1] = -1.0
    direction[no + 4:, 1] = 1.0
    mesh = set()
    for a in range(no):
        for b in range(a + 1, no):
            if np.abs(np.array(obj[a]) - np.array(obj[b])).sum() < 0.0101:
                mesh.add((a, b))
    for base in (no, no + 4):
        for a, b in [(0, 1), (0, 2), (1, 3), (2, 3), (0, 3)]:
            mesh.add((base + a, base + b))
    contact = []
    for i in range(no):
        if node_type[i] != 1:
            continue
        for j in range(no, len(pos)):
            if np.linalg.norm(pos[i] - pos[j]) < 0.008:
                contact.append((i, j))
    return {
        "node_type": torch.tensor(node_type, dtype=torch.int64),
        "position": torch.tensor(pos, dtype=torch.float64),
        "direction": torch.tensor(direction, dtype=torch.float32),
        "mesh_edges": torch.tensor(sorted(mesh), dtype=torch.int64),
        "contact_edges": torch.tensor(contact, dtype=torch.int64).reshape(-1, 2),
        "modulus": 2.5e5,
        "n_object": no,
    }


def write_golden(out_dir, name, cfg, seed):
    import os
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    g = golden_graph(rng)
    net = Net(cfg)
    # perturb biases and LayerNorm gains so every parameter matters
    with torch.no_grad():
        for n, p in net.named_parameters():
            if n.endswith("bias") or "layer_norm" in n:
                p.add_(torch.randn_like(p) * 0.1)
    fc = cfg["features"]
    dn = 9 + (fc["force_placement"] == "all_nodes")
    dc = 4 + (fc["force_placement"] == "contact_edges")
    norms = {}
    for key, d in [("node", dn), ("mesh_edge", 5), ("contact_edge", dc), ("output", 4)]:
        norms[f"{key}.mean"] = torch.tensor(rng.normal(0, 0.01, d), dtype=torch.float32)
        norms[f"{key}.std"] = torch.tensor(rng.uniform(0.005, 0.02, d), dtype=torch.float32)
    norms["mesh_edge.mean"][4] = 1e5
    norms["mesh_edge.std"][4] = 2e5
    norms["output.mean"][0] = 1.0
    norms["output.std"][0] = 0.5
    d = os.path.join(out_dir, name)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, "config.json"), "w") as f:
        json.dump({"format": "defgrasp-nn-model/1", "model": cfg}, f, indent=2)
    save_safetensors(os.path.join(d, "weights.safetensors"), dict(net.state_dict()))
    save_safetensors(os.path.join(d, "normalizers.safetensors"), norms)
    pos = g["position"].float()
    forces = [3.0, 11.5]
    expected = {}
    targets = torch.tensor(rng.normal(0, 1, (g["n_object"], 4)), dtype=torch.float32)
    targets[:, 0] = torch.tensor(rng.uniform(0, 2000, g["n_object"]), dtype=torch.float32)
    targets[:, 1:] *= 1e-3
    for s, f in enumerate(forces):
        with torch.no_grad():
            out, st, di, (fn, fm, fcn) = predict(net, norms, g, pos, f)
        expected[f"out_{s}"] = out
        expected[f"stress_{s}"] = st
        expected[f"displacement_{s}"] = di
        expected[f"node_features_{s}"] = fn
        expected[f"mesh_features_{s}"] = fm
        expected[f"contact_features_{s}"] = fcn
        expected[f"loss_{s}"] = loss_fn(out, normalized_targets(cfg, norms, targets)).reshape(1)
    graph = {k: v for k, v in g.items() if torch.is_tensor(v)}
    graph["modulus"] = torch.tensor([g["modulus"]], dtype=torch.float64)
    graph["n_object"] = torch.tensor([g["n_object"]], dtype=torch.int64)
    graph["force"] = torch.tensor(forces, dtype=torch.float64)
    graph["targets"] = targets
    save_safetensors(os.path.join(d, "graph.safetensors"), graph)
    save_safetensors(os.path.join(d, "expected.safetensors"), expected)


def golden(out_dir):
    a = base_config()
    b = base_config()
    b.update({"shared_blocks": True, "shared_edge_mlp": True, "layer_norm": False, "log_stress": False, "blocks": 4})
    b["features"] = {"force_placement": "all_nodes", "force_per_contact_edge": False, "log_modulus": True}
    c = base_config()
    c.update({"heads": "stress_only", "layer_norm": False, "log_stress": False})
    write_golden(out_dir, "per_block_layernorm", a, 1)
    write_golden(out_dir, "shared_force_on_nodes", b, 2)
    write_golden(out_dir, "stress_only", c, 3)


# ---------------------------------------------------------------------------- bench

def paper_config():
    cfg = base_config()
    cfg.update({"latent": 128, "blocks": 15, "layer_norm": False, "log_stress": False})
    return cfg


def bench(path, threads, reps):
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    t = load_safetensors(path)
    cfg = paper_config()
    net = Net(cfg)
    idx = (t["mesh_senders"], t["mesh_receivers"], t["contact_senders"], t["contact_receivers"])
    node, mesh, contact, oi, target = t["node"], t["mesh_edge"], t["contact_edge"], t["object_index"], t["target"]
    opt = torch.optim.Adam(net.parameters(), lr=1e-5)

    def fwd():
        with torch.no_grad():
            return net(node, mesh, contact, idx, oi)

    def step():
        opt.zero_grad()
        loss = loss_fn(net(node, mesh, contact, idx, oi), target)
        loss.backward()
        opt.step()
        return loss

    fwd()
    step()
    tf = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fwd()
        tf.append(time.perf_counter() - t0)
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        step()
        ts.append(time.perf_counter() - t0)
    print(json.dumps({"forward_ms": 1e3 * float(np.median(tf)), "train_step_ms": 1e3 * float(np.median(ts)),
                      "threads": torch.get_num_threads(), "torch": torch.__version__}))


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "golden":
        golden(sys.argv[2])
    elif len(sys.argv) >= 3 and sys.argv[1] == "bench":
        threads = int(sys.argv[3]) if len(sys.argv) > 3 else 2
        reps = int(sys.argv[4]) if len(sys.argv) > 4 else 3
        bench(sys.argv[2], threads, reps)
    else:
        sys.exit(__doc__)
