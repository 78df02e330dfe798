"""Item 6 experiments: what makes the natural-image siamese CaffeNet learn."""
import argparse, json, math, time, sys
import numpy as np, torch, torch.nn as nn, torch.nn.functional as F
sys.path.insert(0, ".")  # run from the repository root
from features.egomotion.natural_data import load_natural_images
from features.egomotion.natural_pairs import CameraRanges, sample_camera_pairs
from features.egomotion.networks import natural_siamese, normalize_rgb, he_init
from features.egomotion.notation import OutputHeads

ap = argparse.ArgumentParser()
ap.add_argument("--name", required=True)
ap.add_argument("--bn", action="store_true")
ap.add_argument("--shift", type=float, default=0.125); ap.add_argument("--zoom", type=float, default=1.2); ap.add_argument("--rot", type=float, default=15)
ap.add_argument("--image-size", type=int, default=256); ap.add_argument("--n-images", type=int, default=1000)
ap.add_argument("--crop", type=int, default=99); ap.add_argument("--batch", type=int, default=16)
ap.add_argument("--lr", type=float, default=1e-3); ap.add_argument("--iters", type=int, default=2000)
ap.add_argument("--coarse", action="store_true"); ap.add_argument("--min-std", type=float, default=0.0)
ap.add_argument("--min-scale", type=float, default=0.5)
ap.add_argument("--threads", type=int, default=1); ap.add_argument("--seed", type=int, default=0)
ap.add_argument("--save", default="")
ap.add_argument("--corr", default="", help="comma list of levels: relu2,relu5")
a = ap.parse_args()
torch.set_num_threads(a.threads); torch.manual_seed(a.seed)
ranges = CameraRanges(shift=a.shift, zoom=a.zoom, rotation=a.rot)
tr = load_natural_images(a.n_images, a.image_size, a.seed); ho = load_natural_images(200, a.image_size, a.seed + 1)
P = lambda im: torch.from_numpy(np.ascontiguousarray(im.images)).permute(0, 3, 1, 2).contiguous()
photos, hphotos = P(tr), P(ho)
net = natural_siamese(a.crop)

def add_bn(mod):
    heads = {id(m) for o in mod.modules() if isinstance(o, OutputHeads) for m in o.heads.values()}
    for name, child in list(mod.named_children()):
        if isinstance(child, nn.Conv2d):
            setattr(mod, name, nn.Sequential(child, nn.BatchNorm2d(child.out_channels)))
        elif isinstance(child, nn.Linear) and id(child) not in heads:
            setattr(mod, name, nn.Sequential(child, nn.BatchNorm1d(child.out_features)))
        else:
            add_bn(child)
if a.bn: add_bn(net)

def correlation(fa, fb, d):
    """FlowNet-C's correlation: channel-normalised dot products of fa(p) and fb(p + delta), |delta| <= d."""
    na, nb = F.normalize(fa, dim=1), F.normalize(fb, dim=1)
    h, w = fa.shape[-2:]
    pb = F.pad(nb, (d, d, d, d))
    out = [(na * pb[:, :, d + dy:d + dy + h, d + dx:d + dx + w]).sum(1) for dy in range(-d, d + 1) for dx in range(-d, d + 1)]
    return torch.stack(out, 1)

class CorrNet(nn.Module):
    def __init__(self, base, levels, crop):
        super().__init__()
        self.base = base; self.levels = levels
        self.cut = {"relu2": 6, "relu5": len(base)}
        self.disp = {"relu2": 4, "relu5": 2}
        x = torch.zeros(2, 3, crop, crop); branches = {}; n = 0
        with torch.no_grad():
            for lv in levels:
                f = base[: self.cut[lv]](x); h = f.shape[-1]; k = (2 * self.disp[lv] + 1) ** 2
                branches[lv] = nn.Sequential(nn.Conv2d(k, 128, 3, padding=1, stride=2 if h >= 9 else 1), nn.BatchNorm2d(128), nn.ReLU(),
                                             nn.Conv2d(128, 64, 3, padding=1), nn.BatchNorm2d(64), nn.ReLU(), nn.Flatten())
                n += branches[lv](torch.zeros(2, k, h, h)).shape[1]
        self.branches = nn.ModuleDict(branches)
        self.fc = nn.Sequential(nn.Linear(n, 500), nn.ReLU(), nn.Dropout(0.5))
        self.heads = nn.ModuleDict({k: nn.Linear(500, 20) for k in ("tx", "ty", "zoom", "rotation")})
        for hd in self.heads.values(): nn.init.normal_(hd.weight, std=0.01); nn.init.zeros_(hd.bias)
    def forward(self, a, b):
        x = torch.cat([a, b]); feats = []; start = 0
        for lv in sorted(self.levels, key=lambda l: self.cut[l]):
            x = self.base[start: self.cut[lv]](x); start = self.cut[lv]
            fa, fb = x.chunk(2)
            feats.append(self.branches[lv](correlation(fa, fb, self.disp[lv])))
        z = self.fc(torch.cat(feats, 1))
        return {k: hd(z) for k, hd in self.heads.items()}
if a.corr: net = CorrNet(net.base, a.corr.split(","), a.crop)
g = torch.Generator().manual_seed(a.seed)

def draw(gen, ph, n):
    while True:
        p = sample_camera_pairs(ph, n * (2 if a.min_std else 1), a.crop, gen, ranges, min_scale_fraction=a.min_scale)
        if not a.min_std: return p
        keep = (p.a.flatten(1).std(1) >= a.min_std).nonzero().flatten()[:n]
        if len(keep) == n:
            p.a, p.b = p.a[keep], p.b[keep]; p.labels = {k: v[keep] for k, v in p.labels.items()}; return p

def loss_fn(logits, labels):
    tot = 0
    for k, z in logits.items():
        z = z.float(); y = labels[k]; tot = tot + F.cross_entropy(z, y)
        if a.coarse:
            lp = F.log_softmax(z, 1)
            for gsz in (10, 5, 2):  # groups of gsz bins: 2, 4, 10 groups
                glp = lp.view(len(z), -1, gsz).logsumexp(2)
                tot = tot + F.nll_loss(glp, y // gsz)
    return tot

opt = torch.optim.Adam(net.parameters(), lr=a.lr)
hist = []; win = []; t0 = time.time()
for it in range(a.iters):
    lr = a.lr * min(1, (it + 1) / max(1, int(0.05 * a.iters))) * (0.1 if it >= 0.75 * a.iters else 1)
    for gr in opt.param_groups: gr["lr"] = lr
    p = draw(g, photos, a.batch)
    net.train()
    out = net(normalize_rgb(p.a), normalize_rgb(p.b))
    loss = loss_fn(out, p.labels)
    opt.zero_grad(); loss.backward(); opt.step()
    win.append([float(loss)] + [float((out[k].argmax(1) == p.labels[k]).float().mean()) for k in ("tx", "ty", "zoom", "rotation")])
    if (it + 1) % 100 == 0:
        m = np.mean(win, 0); win = []
        row = dict(it=it + 1, s=round(time.time() - t0), loss=round(m[0], 3), tx=round(m[1], 3), ty=round(m[2], 3), zoom=round(m[3], 3), rot=round(m[4], 3))
        hist.append(row); print(json.dumps(row), flush=True)
# held-out
net.eval(); hg = torch.Generator().manual_seed(99); corr = {k: 0 for k in ("tx", "ty", "zoom", "rotation")}; n = 0
with torch.no_grad():
    for _ in range(8):
        p = draw(hg, hphotos, 64); out = net(normalize_rgb(p.a), normalize_rgb(p.b)); n += 64
        for k in corr: corr[k] += int((out[k].argmax(1) == p.labels[k]).sum())
print("HELDOUT", a.name, {k: round(v / n, 3) for k, v in corr.items()}, "seconds", round(time.time() - t0), flush=True)
if a.save: torch.save(net.state_dict(), a.save)
