"""Multi-Transmotion: a cross-modality transformer per agent, then a social transformer over the scene.

Reads top to bottom:
  1. every (agent, modality, frame[, joint]) becomes one token: a modality-specific linear map of its coordinates,
     plus a bi-directional time encoding on the 50 fps grid, plus a joint-identity embedding (pose) or an
     agent-identity embedding (trajectory). Future steps are learned query tokens.
  2. invalid tokens (absent frames, missing joints, missing modalities, masked in pre-training) are dropped and the
     valid ones are packed per agent, padded to the longest agent with a boolean key mask;
  3. cross-modality transformer per agent;
  4. trajectory and 3D-pose tokens of all agents of a scene are packed into one sequence (ego first); social
     transformer, whose last layer computes only the ego's tokens;
  5. heads: K trajectory modes + mode scores from the ego's trajectory queries; 3D pose from its pose queries
     (one per future frame and joint, as the paper; or, with ``model.pose_query_knots``, one per joint giving
     that joint's offsets from its last observed position at a few knots over the horizon).

Shapes: B scenes, A agent slots, R real agents (rows), To/Tp observed/predicted trajectory frames, Tpo/Tpp
observed/predicted pose frames, J joints, d hidden size, K modes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .baselines import constant_velocity
from .config import MaskConfig, ModelConfig
from .data import Batch

# token types; the trajectory/pose-3D ones go on to the social transformer
TRAJ_OBS, TRAJ_QUERY, BOX3D, BOX2D, POSE3D_OBS, POSE3D_QUERY, POSE2D_OBS = range(7)
N_TYPES = 7
SOCIAL_TYPES = (TRAJ_OBS, TRAJ_QUERY, POSE3D_OBS, POSE3D_QUERY)
QUERY_TYPES = (TRAJ_QUERY, POSE3D_QUERY)
# each type reads its coordinates from its own slice of one feature vector; one bias-free linear on that vector is
# the set of modality-specific linears (block structure), and the per-type embedding is their bias (and the query)
FEATURE_SLICES = {TRAJ_OBS: (0, 2), BOX3D: (2, 9), BOX2D: (9, 13), POSE3D_OBS: (13, 16), POSE2D_OBS: (16, 18)}
N_FEATURES = 18


def grid_indices(n_obs: int, n_pred: int, fps: float, max_fps: int) -> tuple[Tensor, Tensor]:
    """Bi-directional indices on the max_fps grid: obs step i -> (n_obs-1-i)*s (0 = last observation, counting
    back), future step j -> j*s (0 = first prediction, counting forward), with s = max_fps / fps."""
    s = stride(fps, max_fps)
    return (torch.arange(n_obs - 1, -1, -1) * s, torch.arange(n_pred) * s)


def knot_weights(n_frames: int, knots: int) -> Tensor:
    """(n_frames, knots) linear-interpolation weights: future frame i (1-based) lies at i / n_frames of the horizon,
    knot k (1-based) at k / knots, and the value at 0 (the last observation) is 0."""
    u = torch.arange(1, n_frames + 1, dtype=torch.float64) * knots / n_frames  # position in knot units, (0, K]
    lo = torch.floor(u).clamp(max=knots - 1)
    f = u - lo  # weight of knot lo + 1 (1-based); 1 - f of knot lo (knot 0 is the fixed 0)
    w = torch.zeros(n_frames, knots + 1, dtype=torch.float64)
    rows = torch.arange(n_frames)
    w[rows, lo.long()] = 1 - f
    w[rows, lo.long() + 1] += f
    return w[:, 1:].float()


def stride(fps: float, max_fps: int) -> int:
    s = round(max_fps / fps)
    if s < 1 or abs(s * fps - max_fps) > 1e-6 * max_fps:
        raise ValueError(f"{fps:g} fps does not divide the model's {max_fps} fps time grid")
    return s


class Block(nn.Module):
    """Pre-LayerNorm transformer layer on packed sequences with a boolean key mask (True = real token)."""

    def __init__(self, d: int, n_heads: int, d_ff: int, dropout: float):
        super().__init__()
        self.n_heads, self.dropout = n_heads, dropout
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.q, self.kv, self.proj = nn.Linear(d, d), nn.Linear(d, 2 * d), nn.Linear(d, d)
        self.mlp = nn.Sequential(nn.Linear(d, d_ff), nn.ReLU(), nn.Linear(d_ff, d))
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, key_ok: Tensor, n_query: int | None = None) -> Tensor:
        # x (N, L, d), key_ok (N, L); with n_query only the first n_query positions are computed -> (N, n_query, d)
        N, L, d = x.shape
        h = self.ln1(x)
        resid, hq = (x, h) if n_query is None else (x[:, :n_query], h[:, :n_query])
        q = self.q(hq).view(N, -1, self.n_heads, d // self.n_heads).transpose(1, 2)  # (N, H, Lq, dh)
        k, v = self.kv(h).view(N, L, 2, self.n_heads, d // self.n_heads).permute(2, 0, 3, 1, 4)  # (N, H, L, dh)
        mask = None if bool(key_ok.all()) else key_ok[:, None, None, :]  # broadcast, never an L x L tensor
        # no dropout on attention weights: it would force the slow math kernel (residual dropout only)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        x = resid + self.drop(self.proj(y.transpose(1, 2).reshape(N, -1, d)))
        return x + self.drop(self.mlp(self.ln2(x)))


class MultiTransmotion(nn.Module):
    def __init__(self, cfg: ModelConfig, mask: MaskConfig | None = None):
        super().__init__()
        cfg = cfg.resolved()
        self.cfg, self.mask = cfg, mask or MaskConfig(enabled=False)
        self.drop_tokens = True  # False: feed invalid tokens as zeros (the reference's way; for benchmarks only)
        d, J = cfg.d_model, cfg.num_joints
        self.n_obs_grid = math.ceil(cfg.max_obs_seconds * cfg.max_fps)
        self.n_fut_grid = math.ceil(cfg.max_pred_seconds * cfg.max_fps)
        # time tables, one per token type: observed types use an obs table, query types a future table
        sizes = [self.n_fut_grid if t in QUERY_TYPES else self.n_obs_grid for t in range(N_TYPES)]
        self.register_buffer("time_offset", torch.tensor([0] + sizes[:-1]).cumsum(0), persistent=False)
        self.tokenizer = nn.Linear(N_FEATURES, d, bias=False)  # modality-specific linears, block-structured
        self.type_emb = nn.Embedding(N_TYPES, d)  # their biases; for query types the learned query vector
        self.time_emb = nn.Embedding(sum(sizes), d)
        self.joint_emb = nn.Embedding(2 * J + 1, d, padding_idx=2 * J)  # 3D joints, 2D joints, none
        self.agent_emb = nn.Embedding(cfg.max_agents, d)  # on trajectory tokens only
        self.emb_drop = nn.Dropout(cfg.dropout)
        self.cmt = nn.ModuleList(Block(d, cfg.n_heads, cfg.d_ff, cfg.dropout) for _ in range(cfg.cmt_layers))
        self.social = nn.ModuleList(Block(d, cfg.n_heads, cfg.d_ff, cfg.dropout) for _ in range(cfg.social_layers))
        self.ln_f = nn.LayerNorm(d)
        self.traj_head = nn.Linear(d, 2 * cfg.k_modes)
        self.score_head = nn.Linear(d, cfg.k_modes)
        self.pose_head = nn.Linear(d, 3 * max(cfg.pose_query_knots, 1))
        self.apply(self._init)

    @staticmethod
    def _init(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, std=0.02)
            if m.padding_idx is not None:
                m.weight.data[m.padding_idx].zero_()

    def positional(self, typ: Tensor, grid: Tensor, joint: Tensor) -> Tensor:
        """What a token carries besides its coordinates: its type (modality bias / learned query), its time on the
        max_fps grid (bi-directional: one table for observations, one for the future), its joint identity.
        Time and joint are separate embeddings, so a joint at a given time is encoded the same at every fps."""
        return self.type_emb(typ) + self.time_emb(self.time_offset[typ] + grid) + self.joint_emb(joint)

    # ---------------------------------------------------------------- 1. which tokens exist
    def token_validity(self, b: Batch, inputs: Sequence[str] | None = None) -> tuple[dict[str, Tensor], Tensor]:
        """Valid observed tokens per modality, after input restriction and (in training) the dynamic masks.
        Returns ({modality: bool (B, A, T[, J])}, ego pose queries bool (B, Tpp, J))."""
        allowed = set(self.cfg.modalities) & (set(inputs) if inputs is not None else set(b.valid))
        valid = {m: (v & b.agent_mask.view(*b.agent_mask.shape, *[1] * (v.dim() - 2))) if m in allowed
                 else torch.zeros_like(v) for m, v in b.valid.items()}
        B, J, Tpp = b.agent_mask.shape[0], self.cfg.num_joints, b.pose_pred_frames
        dev = b.agent_mask.device
        if self.cfg.predict_pose and "pose3d" in valid and Tpp > 0:
            seen = valid["pose3d"][:, 0].any(1)  # (B, J): joints the ego shows in its observation
            pose_q = seen[:, None, :].expand(B, Tpp, J).clone()
        else:
            pose_q = torch.zeros(B, Tpp, J, dtype=torch.bool, device=dev)
        k = self.mask
        if self.training and k.enabled:
            A = b.agent_mask.shape[1]
            for m in ("traj", "bbox3d", "bbox2d"):  # temporal mask r_t, per (scene, agent, frame)
                if m in valid and k.temporal_ratio > 0:
                    valid[m] &= torch.rand(valid[m].shape, device=dev) >= k.temporal_ratio
            for m in ("bbox3d", "bbox2d", "pose3d", "pose2d"):  # modality mask, per (scene, agent)
                if m in valid and k.modality_drop_prob > 0:
                    keep = torch.rand(B, A, device=dev) >= k.modality_drop_prob
                    valid[m] &= keep.view(B, A, *[1] * (valid[m].dim() - 2))
            if k.spatial:  # r_s ~ U(min, max) per scene; floor(J r_s) joints removed at every frame and agent
                r_s = k.spatial_min + (k.spatial_max - k.spatial_min) * torch.rand(B, device=dev)
                rank = torch.rand(B, J, device=dev).argsort(1).argsort(1)  # a random permutation per scene
                kept = rank >= torch.floor(J * r_s)[:, None]  # (B, J)
                for m in ("pose3d", "pose2d"):
                    if m in valid:
                        valid[m] &= kept[:, None, None, :]
                pose_q &= kept[:, None, :]
        return valid, pose_q

    # ---------------------------------------------------------------- 2. tokens, packed per agent
    def forward(self, b: Batch, inputs: Sequence[str] | None = None) -> dict[str, Tensor]:
        cfg, d, J = self.cfg, self.cfg.d_model, self.cfg.num_joints
        B, A = b.agent_mask.shape
        To, Tp, Tpo, Tpp = b.obs_frames, b.pred_frames, b.pose_obs_frames, b.pose_pred_frames
        dev = b.agent_mask.device
        valid, pose_q = self.token_validity(b, inputs)
        rows = b.agent_mask.nonzero()  # (R, 2): (scene, agent), ego rows first within each scene
        scene, agent = rows[:, 0], rows[:, 1]
        R = rows.shape[0]
        if int(agent.max()) >= cfg.max_agents:
            raise ValueError(f"{int(agent.max()) + 1} agents in a scene, the model has room for {cfg.max_agents}")

        # the layout of one agent's tokens: (type, frame, joint) per segment, then feature / validity per row
        obs_t, fut_t = grid_indices(To, Tp, b.fps, cfg.max_fps)
        pobs_t, pfut_t = grid_indices(Tpo, Tpp, b.fps, cfg.max_fps)
        if To and int(obs_t[0]) >= self.n_obs_grid or (Tp and int(fut_t[-1]) >= self.n_fut_grid):
            raise ValueError(f"{To} observed / {Tp} predicted frames at {b.fps:g} fps exceed the model's time tables "
                             f"({cfg.max_obs_seconds:g} s / {cfg.max_pred_seconds:g} s)")
        joints = torch.arange(J)
        knots = cfg.pose_query_knots
        n_pq = min(Tpp, 1) if knots else Tpp  # pose query frames per joint
        # a per-joint query carries its joint's last observed value (the reference's "keep padding"; 0 in the
        # displacement representation, the current posture in the root-relative one)
        q_feat = b.x["pose3d"][:, :, -1:] if knots and "pose3d" in b.x else None
        segments = [  # (type, time index (n,), joint index (n,), features (R, n, f) or None, valid (R, n))
            (TRAJ_OBS, obs_t, None, b.x["traj"], valid["traj"]),
            (TRAJ_QUERY, fut_t, None, None, b.agent_mask.new_ones(B, A, Tp)),
            (BOX3D, obs_t, None, b.x.get("bbox3d"), valid.get("bbox3d")),
            (BOX2D, obs_t, None, b.x.get("bbox2d"), valid.get("bbox2d")),
            (POSE3D_OBS, pobs_t.repeat_interleave(J), joints.repeat(Tpo), b.x.get("pose3d"), valid.get("pose3d")),
            (POSE3D_QUERY, pfut_t[:n_pq].repeat_interleave(J), joints.repeat(n_pq), q_feat, None),
            (POSE2D_OBS, pobs_t.repeat_interleave(J), J + joints.repeat(Tpo), b.x.get("pose2d"), valid.get("pose2d")),
        ]
        types, times, jids, feats, oks = [], [], [], [], []
        for typ, t, j, x, ok in segments:
            n = t.numel()
            if n == 0 or (typ not in (TRAJ_OBS, TRAJ_QUERY, POSE3D_QUERY) and (x is None or ok is None)):
                continue
            if typ == POSE3D_QUERY and not bool(pose_q.any()):
                continue
            if self.drop_tokens and ok is not None and typ != TRAJ_OBS and not bool(ok.any()):
                continue  # nothing valid in this segment: skip building it at all
            types.append(torch.full((n,), typ))
            times.append(t)
            jids.append(torch.full((n,), 2 * J) if j is None else j)
            if x is None:
                feats.append(torch.zeros(R, n, N_FEATURES, device=dev))
            else:
                lo, hi = FEATURE_SLICES[POSE3D_OBS if typ == POSE3D_QUERY else typ]
                f = x[scene, agent].reshape(R, n, hi - lo)
                feats.append(F.pad(f, (lo, N_FEATURES - hi)))
            if typ == POSE3D_QUERY:  # ego only
                ok_r = (agent == 0)[:, None] & pose_q[scene, :n_pq].reshape(R, n)
            elif ok is None:
                ok_r = torch.zeros(R, n, dtype=torch.bool, device=dev)
            else:
                ok_r = ok[scene, agent].reshape(R, n)
            oks.append(ok_r)
        typ_l, time_l, joint_l = (torch.cat(v).to(dev) for v in (types, times, jids))  # (L,)
        feat, ok = torch.cat(feats, 1), torch.cat(oks, 1)  # (R, L, 18), (R, L)
        if not self.drop_tokens:  # reference behaviour: absent or masked tokens are zeros that still attend
            feat = feat * ok[..., None]
            ok = ((typ_l != POSE3D_QUERY)[None, :] | ok) & (feat.new_ones(R, 1) > 0)

        # pack: valid tokens first (stable, so layout order is kept). Agents are bucketed by token count so that a
        # trajectory-only neighbour is not padded to the ego's pose length; each bucket is trimmed to its longest.
        counts = ok.sum(1)
        is_social = torch.zeros(N_TYPES, dtype=torch.bool, device=dev)
        is_social[list(SOCIAL_TYPES)] = True
        toks, tok_rows, tok_layout = [], [], []
        for rows_b in self._buckets(counts):
            nb, Lb = rows_b.numel(), int(counts[rows_b].max())
            order = torch.argsort((~ok[rows_b]).to(torch.int8), dim=1, stable=True)[:, :Lb]  # (nb, Lb) layout positions
            key_ok = torch.arange(Lb, device=dev)[None, :] < counts[rows_b, None]
            typ = typ_l[order]
            f = torch.gather(feat[rows_b], 1, order[..., None].expand(nb, Lb, N_FEATURES))
            is_traj = ((typ == TRAJ_OBS) | (typ == TRAJ_QUERY))[..., None]
            h = self.tokenizer(f) + self.positional(typ, time_l[order], joint_l[order]) \
                + is_traj * self.agent_emb(agent[rows_b])[:, None, :]  # (nb, Lb, d)
            h = self.emb_drop(h)
            # ------------------------------------------------------------ 3. cross-modality transformer
            for blk in self.cmt:
                h = blk(h, key_ok)
            social = key_ok & is_social[typ]  # trajectory and 3D-pose tokens go on
            toks.append(h[social])
            tok_rows.append(rows_b[:, None].expand(nb, Lb)[social])
            tok_layout.append(order[social])

        # ---------------------------------------------------------------- 4. social transformer
        tok, tok_row, tok_layout = torch.cat(toks), torch.cat(tok_rows), torch.cat(tok_layout)
        key = tok_row * (tok_layout.max() + 1) + tok_layout
        srt = torch.argsort(key)  # ordered by (scene, agent, layout position): each scene's ego comes first
        tok, tok_row, tok_layout = tok[srt], tok_row[srt], tok_layout[srt]
        tok_scene = scene[tok_row]
        tok_ego = agent[tok_row] == 0
        per_scene = torch.bincount(tok_scene, minlength=B)
        start = per_scene.cumsum(0) - per_scene
        pos = torch.arange(tok.shape[0], device=dev) - start[tok_scene]
        Ls = int(per_scene.max())
        s = tok.new_zeros(B, Ls, d)
        s[tok_scene, pos] = tok
        s_ok = torch.arange(Ls, device=dev)[None, :] < per_scene[:, None]
        n_ego = int(torch.bincount(tok_scene[tok_ego], minlength=B).max())
        for i, blk in enumerate(self.social):
            s = blk(s, s_ok, n_query=n_ego if i == len(self.social) - 1 else None)
        s = self.ln_f(s)  # (B, n_ego, d): the ego's tokens only

        # ---------------------------------------------------------------- 5. heads on the ego's query tokens
        e_scene, e_pos, e_lay = tok_scene[tok_ego], pos[tok_ego], tok_layout[tok_ego]
        e_typ = typ_l[e_lay]
        q_traj = e_typ == TRAJ_QUERY
        step = e_lay[q_traj] - int((typ_l == TRAJ_QUERY).nonzero()[0])
        traj_h = s.new_zeros(B, Tp, d)
        traj_h[e_scene[q_traj], step] = s[e_scene[q_traj], e_pos[q_traj]]
        traj = self.traj_head(traj_h).view(B, Tp, cfg.k_modes, 2)  # (B, Tp, K, 2)
        if cfg.cv_anchor:  # the modes are offsets from the constant-velocity extrapolation of the ego
            if cfg.anchor_time_scale:  # ... that grow with the horizon: the head predicts m/s, not m
                ahead = torch.arange(1, Tp + 1, device=traj.device, dtype=traj.dtype) / b.fps  # (Tp,) seconds
                traj = traj * ahead[None, :, None, None]
            traj = traj + constant_velocity(b)[:, :, None, :]
        scores = self.score_head(traj_h.mean(1))  # (B, K)
        out = {"traj": traj, "scores": scores}
        if Tpp > 0:
            q_pose = e_typ == POSE3D_QUERY
            has_q = bool((typ_l == POSE3D_QUERY).any())
            first = int((typ_l == POSE3D_QUERY).nonzero()[0]) if has_q else 0
            k_idx = e_lay[q_pose] - first  # frame-major, joint-minor
            if knots:  # per joint: offsets at the knots -> every predicted frame, plus the last observed pose
                coef = s.new_zeros(B, J, knots, 3)
                coef[e_scene[q_pose], k_idx] = self.pose_head(s[e_scene[q_pose], e_pos[q_pose]]).view(-1, knots, 3)
                last = b.x["pose3d"][:, 0, -1] if "pose3d" in b.x else s.new_zeros(B, J, 3)  # zeros where absent
                pose = torch.einsum("tk,bjkc->btjc", knot_weights(Tpp, knots).to(s), coef) + last[:, None]
                out["pose"] = pose  # (B, Tpp, J, 3)
            else:
                pose = s.new_zeros(B, Tpp * J, 3)
                pose[e_scene[q_pose], k_idx] = self.pose_head(s[e_scene[q_pose], e_pos[q_pose]])
                out["pose"] = pose.view(B, Tpp, J, 3)  # (B, Tpp, J, 3)
            out["pose_valid"] = pose_q  # which joints were predicted
        return out

    def _buckets(self, counts: Tensor) -> list[Tensor]:
        """Row indices grouped by similar token count (sorted; a new group when the count grows past 1.5x the
        group's smallest), so padding inside a group stays small. One group when everything is alike."""
        if not self.drop_tokens:
            return [torch.arange(counts.numel(), device=counts.device)]
        srt = torch.argsort(counts)
        c = counts[srt].tolist()
        groups, start = [], 0
        for i in range(1, len(c) + 1):
            if i == len(c) or c[i] > 1.5 * c[start] + 8:
                groups.append(srt[start:i])
                start = i
        return groups

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())
