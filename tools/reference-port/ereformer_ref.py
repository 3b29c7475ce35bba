"""PyTorch port of the EReFormer reference network, written from a description of it (what
docs/architecture.md now gives), not from the reference's own code.

This is NOT the reference's own code (liuxu0303/EReFormer is not available here). It follows the
description literally, including the reference's quirks (architecture §17), so that it can stand in
for the reference when timing:

* GRViT attention in the N x N form the reference computes: A = phi(q) phi(k)^T, then A v,
  no normaliser, no scale, no softmax (quirk 2). The associative shortcut is NOT used.
* Window attention: zero padding after the norm, padded tokens not masked, mask -100 built on
  the padded grid, no window clamping (quirk 3); shift mask and position-embedding resize are
  recomputed every forward, like the reference.
* PatchSplitting odd targets via crop + Fold (quirk 4); decoder target sizes, head unflatten and
  final resize from img_size (quirk 5), so the model runs only at input = img_size.
* LN eps 1e-5 everywhere, 1e-6 for the head norm (quirk 6); bicubic align_corners False for the
  position embeddings, True for the final resize (quirk 7).
* Stage widths C_i = embed_dim * 2^i (the golden model's load-time patch of quirk 1).

Module and parameter names follow the reference, so the reference state dict loads strictly:
``E2DepthTransformerRecurrent.transformerrecurrent`` is a ``TransformerRecurrent`` whose keys are
those of the tiny golden checkpoint (architecture §12) (``load_reference_state_dict`` accepts keys
with or without the ``transformerrecurrent.`` prefix).

``TransformerRecurrent.forward(x, prev_states, taps=None) -> (depth, new_states)``;
``taps`` (a dict) collects the intermediates under the golden files' names when given.
"""

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

PRESETS = {
    "swin-t": dict(embed_dim=96, depth=[2, 2, 6, 2], num_heads=[3, 6, 12, 24], window_size=7),
    "swin-s": dict(embed_dim=96, depth=[2, 2, 18, 2], num_heads=[3, 6, 12, 24], window_size=7),
    "tiny": dict(embed_dim=6, depth=[2, 2, 2, 2], num_heads=[2, 3, 4, 6], window_size=7),
}
PREFIX = "transformerrecurrent."


def _tap(taps, name, t):
    if taps is not None:
        taps[name] = t.detach().clone()


# --------------------------------------------------------------------------------------------
# Window attention (mmseg-style WindowMSA / ShiftWindowMSA, architecture §4.2) and its cross
# version (architecture §9)
# --------------------------------------------------------------------------------------------

def _double_step_seq(step1, len1, step2, len2):
    seq1 = torch.arange(0, step1 * len1, step1)
    seq2 = torch.arange(0, step2 * len2, step2)
    return (seq1[:, None] + seq2[None, :]).reshape(1, -1)


def _relative_position_index(ws):
    coords = _double_step_seq(2 * ws - 1, ws, 1, ws)
    idx = coords + coords.T
    return idx.flip(1).contiguous()


def window_partition(x, ws):
    """[B, H, W, C] -> [B * nW, ws, ws, C]"""
    B, H, W, C = x.shape
    x = x.view(B, H // ws, ws, W // ws, ws, C)
    return x.permute(0, 1, 3, 2, 4, 5).contiguous().view(-1, ws, ws, C)


def window_reverse(windows, H, W, ws):
    """[B * nW, ws, ws, C] -> [B, H, W, C]"""
    B = int(windows.shape[0] / (H * W / ws / ws))
    x = windows.view(B, H // ws, W // ws, ws, ws, -1)
    return x.permute(0, 1, 3, 2, 4, 5).contiguous().view(B, H, W, -1)


def shift_attn_mask(H_pad, W_pad, ws, s, device, dtype):
    """-100 / 0 mask of the shifted windows, built on the padded grid (architecture §4.2)."""
    img_mask = torch.zeros((1, H_pad, W_pad, 1), device=device)
    slices = (slice(0, -ws), slice(-ws, -s), slice(-s, None))
    cnt = 0
    for hs in slices:
        for wsl in slices:
            img_mask[:, hs, wsl, :] = cnt
            cnt += 1
    mask_windows = window_partition(img_mask, ws).view(-1, ws * ws)
    attn_mask = mask_windows.unsqueeze(1) - mask_windows.unsqueeze(2)
    attn_mask = attn_mask.masked_fill(attn_mask != 0, float(-100.0)).masked_fill(attn_mask == 0, float(0.0))
    return attn_mask.to(dtype)


class _RelPosBias(nn.Module):
    def _init_rpb(self, ws, nh):
        self.relative_position_bias_table = nn.Parameter(torch.zeros((2 * ws - 1) ** 2, nh))
        self.register_buffer("relative_position_index", _relative_position_index(ws))

    def _bias(self):
        M = self.window_size * self.window_size
        b = self.relative_position_bias_table[self.relative_position_index.view(-1)]
        return b.view(M, M, -1).permute(2, 0, 1).contiguous()

    def _attend(self, q, k, v, mask):
        B, nh, N, d = q.shape
        q = q * self.scale
        attn = q @ k.transpose(-2, -1)
        attn = attn + self._bias().unsqueeze(0)
        if mask is not None:
            nW = mask.shape[0]
            attn = attn.view(B // nW, nW, nh, N, N) + mask.unsqueeze(1).unsqueeze(0)
            attn = attn.view(-1, nh, N, N)
        attn = attn.softmax(dim=-1)
        x = (attn @ v).transpose(1, 2).reshape(B, N, nh * d)
        return self.proj(x)


class WindowMSA(_RelPosBias):
    def __init__(self, dim, num_heads, window_size):
        super().__init__()
        self.dim, self.num_heads, self.window_size = dim, num_heads, window_size
        self.scale = (dim // num_heads) ** -0.5
        self._init_rpb(window_size, num_heads)
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, mask=None):
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        return self._attend(qkv[0], qkv[1], qkv[2], mask)


class CrossWindowMSA(_RelPosBias):
    def __init__(self, dim, num_heads, window_size):
        super().__init__()
        self.dim, self.num_heads, self.window_size = dim, num_heads, window_size
        self.scale = (dim // num_heads) ** -0.5
        self._init_rpb(window_size, num_heads)
        self.q = nn.Linear(dim, dim, bias=True)
        self.kv = nn.Linear(dim, dim * 2, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, xq, xk, mask=None):
        B, N, C = xq.shape
        nh, d = self.num_heads, C // self.num_heads
        q = self.q(xq).reshape(B, N, 1, nh, d).permute(2, 0, 3, 1, 4)[0]
        kv = self.kv(xk).reshape(B, N, 2, nh, d).permute(2, 0, 3, 1, 4)
        return self._attend(q, kv[0], kv[1], mask)


def _pad_shift(x, hw_shape, ws, s):
    B, L, C = x.shape
    H, W = hw_shape
    assert L == H * W, f"token count {L} != {H}x{W}"
    x = x.view(B, H, W, C)
    pad_r = (ws - W % ws) % ws
    pad_b = (ws - H % ws) % ws
    x = F.pad(x, (0, 0, 0, pad_r, 0, pad_b))
    if s > 0:
        x = torch.roll(x, shifts=(-s, -s), dims=(1, 2))
    return x


def _unshift_crop(attn_windows, hw_shape, H_pad, W_pad, ws, s):
    H, W = hw_shape
    C = attn_windows.shape[-1]
    attn_windows = attn_windows.view(-1, ws, ws, C)
    x = window_reverse(attn_windows, H_pad, W_pad, ws)
    if s > 0:
        x = torch.roll(x, shifts=(s, s), dims=(1, 2))
    if H_pad != H or W_pad != W:
        x = x[:, :H, :W, :].contiguous()
    return x.view(x.shape[0], H * W, C)


class ShiftWindowMSA(nn.Module):
    def __init__(self, dim, num_heads, window_size, shift_size):
        super().__init__()
        self.window_size, self.shift_size = window_size, shift_size
        self.w_msa = WindowMSA(dim, num_heads, window_size)

    def forward(self, query, hw_shape):
        ws, s = self.window_size, self.shift_size
        C = query.shape[-1]
        x = _pad_shift(query, hw_shape, ws, s)
        H_pad, W_pad = x.shape[1], x.shape[2]
        mask = shift_attn_mask(H_pad, W_pad, ws, s, x.device, x.dtype) if s > 0 else None
        win = window_partition(x, ws).view(-1, ws * ws, C)
        out = self.w_msa(win, mask=mask)
        return _unshift_crop(out, hw_shape, H_pad, W_pad, ws, s)


class CrossShiftWindowMSA(nn.Module):
    def __init__(self, dim, num_heads, window_size, shift_size):
        super().__init__()
        self.window_size, self.shift_size = window_size, shift_size
        self.w_msa = CrossWindowMSA(dim, num_heads, window_size)

    def forward(self, query, key, hw_shape):
        ws, s = self.window_size, self.shift_size
        C = query.shape[-1]
        xq = _pad_shift(query, hw_shape, ws, s)
        xk = _pad_shift(key, hw_shape, ws, s)
        H_pad, W_pad = xq.shape[1], xq.shape[2]
        mask = shift_attn_mask(H_pad, W_pad, ws, s, xq.device, xq.dtype) if s > 0 else None
        wq = window_partition(xq, ws).view(-1, ws * ws, C)
        wk = window_partition(xk, ws).view(-1, ws * ws, C)
        out = self.w_msa(wq, wk, mask=mask)
        return _unshift_crop(out, hw_shape, H_pad, W_pad, ws, s)


class FFN(nn.Module):
    """mmcv FFN layout: layers.0.0 = fc1 (+GELU, dropout), layers.1 = fc2 (+dropout)."""

    def __init__(self, dim, hidden):
        super().__init__()
        self.layers = nn.Sequential(
            nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(0.0)),
            nn.Linear(hidden, dim),
            nn.Dropout(0.0),
        )

    def forward(self, x, identity):
        return identity + self.layers(x)


class SwinBlock(nn.Module):
    def __init__(self, dim, num_heads, ffn_hidden, window_size=7, shift=False):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = ShiftWindowMSA(dim, num_heads, window_size, window_size // 2 if shift else 0)
        self.norm2 = nn.LayerNorm(dim)
        self.ffn = FFN(dim, ffn_hidden)

    def forward(self, x, hw_shape):
        identity = x
        x = self.attn(self.norm1(x), hw_shape)
        x = x + identity
        return self.ffn(self.norm2(x), identity=x)


class CrossSwinBlock(nn.Module):
    """CASC (architecture §9): query from the decoder, key/value from the GRViT output."""

    def __init__(self, dim, num_heads, ffn_hidden, window_size=7, shift=False):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.attn = CrossShiftWindowMSA(dim, num_heads, window_size, window_size // 2 if shift else 0)
        self.norm3 = nn.LayerNorm(dim)
        self.ffn = FFN(dim, ffn_hidden)

    def forward(self, q, g, hw_shape):
        identity = q
        x = self.attn(self.norm1(q), self.norm2(g), hw_shape)
        x = x + identity
        return self.ffn(self.norm3(x), identity=x)


# --------------------------------------------------------------------------------------------
# Encoder (mmseg SwinTransformer, architecture §4)
# --------------------------------------------------------------------------------------------

class PatchEmbed(nn.Module):
    def __init__(self, in_chans, dim, patch=4):
        super().__init__()
        self.patch = patch
        self.projection = nn.Conv2d(in_chans, dim, kernel_size=patch, stride=patch, bias=True)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x):
        H, W = x.shape[-2:]
        p = self.patch
        pad_h, pad_w = (-H) % p, (-W) % p  # 'corner' adaptive padding: bottom / right
        if pad_h or pad_w:
            x = F.pad(x, [0, pad_w, 0, pad_h])
        x = self.projection(x)
        hw = (x.shape[2], x.shape[3])
        x = x.flatten(2).transpose(1, 2)
        return self.norm(x), hw


class PatchMerging(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.norm = nn.LayerNorm(4 * dim)
        self.reduction = nn.Linear(4 * dim, 2 * dim, bias=False)

    def forward(self, x, hw_shape):
        B, L, C = x.shape
        H, W = hw_shape
        x = x.view(B, H, W, C).permute(0, 3, 1, 2)
        pad_h, pad_w = H % 2, W % 2
        if pad_h or pad_w:
            x = F.pad(x, [0, pad_w, 0, pad_h])
        x = F.unfold(x, kernel_size=2, stride=2)  # [B, 4C, L'] channel-major (c*4 + 2ki + kj)
        out_hw = ((H + pad_h) // 2, (W + pad_w) // 2)
        x = x.transpose(1, 2)
        x = self.norm(x)
        return self.reduction(x), out_hw


class SwinBlockSequence(nn.Module):
    def __init__(self, dim, depth, num_heads, window_size, downsample):
        super().__init__()
        self.blocks = nn.ModuleList(
            [SwinBlock(dim, num_heads, 4 * dim, window_size, shift=(j % 2 == 1)) for j in range(depth)]
        )
        self.downsample = PatchMerging(dim) if downsample else None

    def forward(self, x, hw_shape):
        for blk in self.blocks:
            x = blk(x, hw_shape)
        if self.downsample is not None:
            down, down_hw = self.downsample(x, hw_shape)
            return down, down_hw, x, hw_shape
        return x, hw_shape, x, hw_shape


class SwinTransformer(nn.Module):
    def __init__(self, embed_dim, depths, num_heads, window_size, in_chans=3):
        super().__init__()
        self.patch_embed = PatchEmbed(in_chans, embed_dim, 4)
        self.stages = nn.ModuleList()
        dims = [embed_dim * 2 ** i for i in range(4)]
        for i in range(4):
            self.stages.append(SwinBlockSequence(dims[i], depths[i], num_heads[i], window_size, downsample=(i < 3)))
        for i in range(4):
            self.add_module(f"norm{i}", nn.LayerNorm(dims[i]))

    def forward(self, x, taps=None):
        x, hw = self.patch_embed(x)
        _tap(taps, "encoder.patch_embed", x)
        outs, hws = [], []
        for i, stage in enumerate(self.stages):
            x, hw_next, raw, raw_hw = stage(x, hw)
            _tap(taps, f"encoder.stage{i}.raw", raw)
            if i < 3:
                _tap(taps, f"encoder.stage{i}.down", x)
            f = getattr(self, f"norm{i}")(raw)
            _tap(taps, f"encoder.stage{i}", f)
            outs.append(f)
            hws.append(raw_hw)
            hw = hw_next
        return outs, hws


# --------------------------------------------------------------------------------------------
# GRViT (architecture §6)
# --------------------------------------------------------------------------------------------

class Mlp(nn.Module):
    def __init__(self, dim, hidden):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)
        self.drop = nn.Dropout(0.1)

    def forward(self, x):
        return self.drop(self.fc2(self.drop(self.act(self.fc1(x)))))


class GRViT(nn.Module):
    def __init__(self, dim, num_heads, mlp_ratio=2):
        super().__init__()
        self.num_heads = num_heads
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.qkv_input = nn.Linear(dim, dim * 3, bias=False)
        self.qkv_state = nn.Linear(dim, dim * 3, bias=False)
        self.proj = nn.Linear(dim, dim)
        self.norm3 = nn.LayerNorm(dim)
        self.update_gate = nn.Linear(2 * dim, dim)
        self.mlp = Mlp(dim, dim * mlp_ratio)

    def forward(self, x, state, pos, taps=None, name=""):
        B, N, C = x.shape
        nh = self.num_heads
        if state is None:
            state = torch.zeros_like(x)
        xp = x + pos
        qkv = self.qkv_input(self.norm1(xp)) + self.qkv_state(self.norm2(state))
        qkv = qkv.reshape(B, N, 3, nh, C // nh).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        q = F.elu(q) + 1.0
        k = F.elu(k) + 1.0
        attn = q @ k.transpose(-2, -1)          # [B, nh, N, N], un-normalised (quirk 2)
        o = (attn @ v).transpose(1, 2).reshape(B, N, C)
        a = self.proj(o)
        _tap(taps, f"{name}.attn", a)
        out = xp + a
        u = torch.sigmoid(self.update_gate(torch.cat([x, state], dim=-1)))
        new_state = state * (1 - u) + a * u
        out = out + self.mlp(self.norm3(out))
        _tap(taps, f"{name}.out", out)
        _tap(taps, f"{name}.state", new_state)
        return out, new_state


# --------------------------------------------------------------------------------------------
# Decoder pieces (architecture §7, §8) and the whole network (architecture §3, §10)
# --------------------------------------------------------------------------------------------

class PatchSplitting(nn.Module):
    def __init__(self, in_dim, out_dim):
        super().__init__()
        self.out_dim = out_dim
        self.increase = nn.Linear(in_dim, 4 * out_dim, bias=False)
        self.norm = nn.LayerNorm(out_dim)

    def forward(self, x, out_size):
        th, tw = out_size
        h, w = math.ceil(th / 2), math.ceil(tw / 2)
        B, L, _ = x.shape
        assert L == h * w, f"PatchSplitting: {L} tokens, expected {h}x{w} for target {th}x{tw}"
        y = self.increase(x).view(B, h, w, 4 * self.out_dim)
        y = y[:, : th // 2, : tw // 2, :]                    # quirk 4: drop the odd last row/col
        y = y.reshape(B, -1, 4 * self.out_dim).transpose(1, 2)
        y = F.fold(y, output_size=(th, tw), kernel_size=2, stride=2)
        y = y.flatten(2).transpose(1, 2)
        return self.norm(y)


class TransformerRecurrent(nn.Module):
    def __init__(self, embed_dim=96, depth=(2, 2, 6, 2), num_heads=(3, 6, 12, 24), window_size=7,
                 img_size=(256, 336), patch_size=4, in_chans=3, num_decoders=4):
        super().__init__()
        depth, num_heads = list(depth), list(num_heads)
        self.img_size = (int(img_size[0]), int(img_size[1]))
        self.patch_size = patch_size
        self.num_decoders = num_decoders
        self.num_heads = num_heads
        C = [embed_dim * 2 ** i for i in range(4)]
        self.dims = C
        ws = window_size
        for i in range(4):
            g = 56 // 2 ** i
            self.register_parameter(f"pos_embed_{i}", nn.Parameter(torch.zeros(1, g * g, C[i])))
        self.norm = nn.LayerNorm(C[0], eps=1e-6)
        self.SwinTransformer = SwinTransformer(embed_dim, depth, num_heads, ws, in_chans)
        for i in range(4):
            self.add_module(f"GRViT_{i}", GRViT(C[i], num_heads[i]))
        self.resblock_0 = SwinBlock(C[3], num_heads[3], 2 * C[3], ws, shift=False)
        self.resblock_1 = SwinBlock(C[3], num_heads[3], 2 * C[3], ws, shift=True)
        self.decoder1_block0 = SwinBlock(C[3], num_heads[3], 2 * C[3], ws, shift=False)
        self.decoder1_block1 = SwinBlock(C[3], num_heads[3], 2 * C[3], ws, shift=True)
        for k, i in ((2, 2), (3, 1), (4, 0)):
            self.add_module(f"PatchSplitting{k - 1}", PatchSplitting(C[i + 1], C[i]))
            self.add_module(f"decoder{k}_query0", CrossSwinBlock(C[i], num_heads[i], 4 * C[i], ws, shift=False))
            self.add_module(f"decoder{k}_query1", CrossSwinBlock(C[i], num_heads[i], 4 * C[i], ws, shift=True))
            self.add_module(f"decoder{k}_block0", SwinBlock(C[i], num_heads[i], 4 * C[i], ws, shift=False))
            self.add_module(f"decoder{k}_block1", SwinBlock(C[i], num_heads[i], 4 * C[i], ws, shift=True))
        self.conv2d0 = nn.Conv2d(C[0], 96, kernel_size=3, padding=1)
        self.head = nn.Sequential(nn.Conv2d(96, 32, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(32, 1, 1))

    # decoder sizes from img_size (quirk 5)
    def _split_targets(self):
        ih, iw = self.img_size
        return [(ih // 16, iw // 16), (ih // 8, iw // 8), (math.ceil(ih / 4), math.ceil(iw / 4))]

    def check_input_size(self, H, W):
        ih, iw = self.img_size
        ok = ih % 16 == 0 and iw % 16 == 0 and ih >= 32 and iw >= 32 and \
            math.ceil(H / 4) == ih // 4 and math.ceil(W / 4) == iw // 4
        if not ok:
            raise ValueError(f"the reference cannot run input {H}x{W} with img_size {ih}x{iw} "
                             "(architecture §11.1: img_size multiple of 16, >= 32, "
                             "ceil(H/4) = img_h/4)")

    def resized_pos_embed(self, i, hw):
        pe = getattr(self, f"pos_embed_{i}")
        g = int(round(math.sqrt(pe.shape[1])))
        C = pe.shape[2]
        pe = pe.reshape(1, g, g, C).permute(0, 3, 1, 2)
        pe = F.interpolate(pe, size=hw, mode="bicubic", align_corners=False)
        return pe.permute(0, 2, 3, 1).reshape(1, hw[0] * hw[1], C)

    def forward(self, x, prev_states=None, taps=None):
        """x [B, Cin, H, W]; prev_states: list of 4 tensors [B, N_i, C_i] or None (reset).
        Returns (depth [B, 1, img_h, img_w], new_states)."""
        B = x.shape[0]
        self.check_input_size(x.shape[2], x.shape[3])
        if prev_states is None:
            prev_states = [None] * self.num_decoders
        feats, hws = self.SwinTransformer(x, taps)

        g, states = [], []
        for i in range(4):
            P = self.resized_pos_embed(i, hws[i])
            _tap(taps, f"pos_embed_{i}.resized", P)
            gi, si = getattr(self, f"GRViT_{i}")(feats[i], prev_states[i], P, taps, f"GRViT_{i}")
            g.append(gi)
            states.append(si)

        hw3 = hws[3]
        r = self.resblock_0(g[3], hw3)
        _tap(taps, "resblock_0", r)
        r = self.resblock_1(r, hw3)
        _tap(taps, "resblock_1", r)
        y = r + g[3]
        _tap(taps, "fuse_stage4", y)
        y = self.decoder1_block0(y, hw3)
        _tap(taps, "decoder1_block0", y)
        y = self.decoder1_block1(y, hw3)
        _tap(taps, "decoder1_block1", y)

        targets = self._split_targets()
        for n, (k, i) in enumerate(((2, 2), (3, 1), (4, 0))):
            hw = targets[n]
            u = getattr(self, f"PatchSplitting{k - 1}")(y, hw)
            _tap(taps, f"PatchSplitting{k - 1}", u)
            q = getattr(self, f"decoder{k}_query0")(u, g[i], hw)
            _tap(taps, f"decoder{k}_query0", q)
            q = getattr(self, f"decoder{k}_query1")(q, g[i], hw)
            _tap(taps, f"decoder{k}_query1", q)
            y = u + q
            _tap(taps, f"fuse_stage{i + 1}", y)
            y = getattr(self, f"decoder{k}_block0")(y, hw)
            _tap(taps, f"decoder{k}_block0", y)
            y = getattr(self, f"decoder{k}_block1")(y, hw)
            _tap(taps, f"decoder{k}_block1", y)

        z = self.norm(y)
        _tap(taps, "norm", z)
        ih, iw = self.img_size
        ps = self.patch_size
        z = z.transpose(1, 2).reshape(B, self.dims[0], math.ceil(ih / ps), math.ceil(iw / ps))
        _tap(taps, "unflatten", z)
        z = self.conv2d0(z)
        _tap(taps, "conv2d0", z)
        z = F.interpolate(z, size=(ih, iw), mode="bicubic", align_corners=True)
        if taps is not None:
            _tap(taps, "resized.ch0to7", z[:, :8])
        depth = torch.sigmoid(self.head(z))
        _tap(taps, "depth", depth)
        return depth, states


class E2DepthTransformerRecurrent(nn.Module):
    """The reference's outer wrapper: keeps the states itself, returns {'pred_depth': ...}."""

    def __init__(self, **kw):
        super().__init__()
        self.transformerrecurrent = TransformerRecurrent(**kw)
        self.states = None

    def reset_states(self):
        self.states = None

    def forward(self, event_tensor):
        depth, self.states = self.transformerrecurrent(event_tensor, self.states)
        return {"pred_depth": depth}


# --------------------------------------------------------------------------------------------
# Construction / loading
# --------------------------------------------------------------------------------------------

def build_from_config(model_cfg, img_size=None):
    """model_cfg = checkpoint['config']['model'] (architecture §1)."""
    return TransformerRecurrent(
        embed_dim=model_cfg["embed_dim"], depth=model_cfg["depth"], num_heads=model_cfg["num_heads"],
        window_size=model_cfg.get("window_size", 7),
        img_size=img_size if img_size is not None else model_cfg["img_size"],
        patch_size=model_cfg.get("patch_size", 4), in_chans=3,
        num_decoders=model_cfg.get("num_decoders", 4))


def build_preset(name, img_size):
    return TransformerRecurrent(img_size=img_size, **PRESETS[name])


def strip_prefix(state_dict):
    if any(k.startswith(PREFIX) for k in state_dict):
        return {k[len(PREFIX):]: v for k, v in state_dict.items() if k.startswith(PREFIX)}
    return dict(state_dict)


def load_reference_state_dict(model, state_dict):
    """Strict load; accepts the checkpoint keys with or without 'transformerrecurrent.'."""
    model.load_state_dict(strip_prefix(state_dict), strict=True)
    return model


def load_checkpoint(path, img_size=None, map_location="cpu"):
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    model = build_from_config(ckpt["config"]["model"], img_size)
    load_reference_state_dict(model, ckpt["state_dict"])
    return model, ckpt


def random_init_(model, seed=0):
    """Any init will do for timing; this one keeps every activation finite and O(1)-ish:
    PyTorch default Linear/Conv init, LN (1, 0), position embeddings and bias tables N(0, 0.02)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.startswith("pos_embed_") or name.endswith("relative_position_bias_table"):
                p.copy_(torch.randn(p.shape, generator=g) * 0.02)
    return model
