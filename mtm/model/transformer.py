"""Multi-Transmotion: a cross-modality transformer per agent, then a social transformer over the scene.

Reads top to bottom (``MultiTransmotion.forward`` calls one method per step):
  1. ``token_validity``: which tokens exist: absent frames, missing joints, missing modalities, the ``inputs``
     restriction and, in training, the pre-training masks;
  2. ``agent_tokens``: every (agent, modality, frame[, joint]) is one token slot; future steps are query slots
     (with ``model.pose_history_knots``, observed 3D pose is one slot per joint, carrying its motion over the whole
     pose observation);
  3. ``cross_modality``: a token is a modality-specific linear map of its coordinates, plus a bi-directional time
     encoding on the 50 fps grid, plus a joint-identity embedding (pose) or an agent-identity embedding
     (trajectory). Only the existing tokens are packed per agent (agents bucketed by token count, padded to the
     bucket's longest with a boolean key mask); cross-modality transformer per agent;
  4. ``social_transformer``: trajectory and 3D-pose tokens of all agents of a scene in one sequence (ego first);
     its last layer computes only the ego's tokens;
  5. ``heads``: K trajectory modes + mode scores from the ego's trajectory queries; 3D pose from its pose queries
     (one per future frame and joint, as the paper; or, with ``model.pose_query_knots``, one per joint giving
     that joint's offsets from its last observed position at a few knots over the horizon; with
     ``model.pose_retrieval`` these queries also carry, and the head adds, the motion that followed the past
     segments most like the present one).

Shapes: B scenes, A agent slots, R real agents (rows), L token slots per agent, To/Tp observed/predicted trajectory
frames, Tpo/Tpp observed/predicted pose frames, J joints, d hidden size, H heads, K modes.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..config import MaskConfig, ModelConfig
from ..data import Batch
from .baselines import constant_velocity, velocity_extrapolation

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


@functools.lru_cache(maxsize=32)
def history_frames_back(n_frames: int, knots: int) -> Tensor:
    """(knots,) float64: how many frames before the last observed one each history knot lies."""
    return (n_frames - 1) * (torch.arange(1, knots + 1, dtype=torch.float64) / knots) ** 2


@functools.lru_cache(maxsize=32)
def history_weights(n_frames: int, knots: int) -> Tensor:
    """(knots, n_frames) linear-interpolation weights of the observed frames at ``knots`` times back from the last
    one: knot k (1-based) lies (k / knots)**2 of the observation's span back, so the knots are densest near the
    present and the last one is the first observed frame."""
    back = history_frames_back(n_frames, knots)
    u = (n_frames - 1) - back  # position among the frames, [0, n_frames - 1]
    lo = torch.floor(u).long().clamp(0, max(n_frames - 2, 0))
    f = u - lo
    w = torch.zeros(knots, n_frames, dtype=torch.float64)
    rows = torch.arange(knots)
    w[rows, lo] = 1 - f
    if n_frames > 1:
        w[rows, lo + 1] += f
    return w.float()


RETRIEVAL_SECONDS = 0.4
"""How much of the recent past ``model.pose_retrieval`` matches against the earlier observation."""


def retrieved_motion(x: Tensor, n_match: int, n_future: int, tau: float = 0.25) -> Tensor:
    """The motion that followed the past segments most like the present one: x (B, A, Tpo, J, 3) observed poses
    -> (B, A, J, n_future, 3). Every earlier segment of ``n_match`` frames that still has ``n_future`` observed
    frames after it is compared with the last ``n_match`` frames (mean squared distance over frames, joints and
    axes); the offsets of each one's next ``n_future`` frames from its last frame are averaged with weights
    softmax(-distance / (tau x the mean distance)). Zeros when the observation holds no such segment."""
    B, A, Tpo, J, _ = x.shape
    S = Tpo - n_match - n_future + 1  # candidate segments
    if S < 1:
        return x.new_zeros(B, A, J, n_future, 3)
    xf = x.flatten(-2)  # (B, A, Tpo, J * 3); loops over the few segments on contiguous slices: 5 x faster than gathers
    now = xf[:, :, -n_match:]
    dist = torch.stack([(xf[:, :, s:s + n_match] - now).square().sum((-1, -2)) for s in range(S)], -1) / (n_match * J)
    w = torch.softmax(-dist / (tau * dist.mean(-1, keepdim=True) + 1e-12), -1)  # (B, A, S)
    # sum_s w_s (x[s + n_match + t] - x[s + n_match - 1]); the weights sum to 1
    motion = -(w[..., None] * xf[:, :, n_match - 1:n_match - 1 + S]).sum(2, keepdim=True)  # (B, A, 1, J * 3)
    for s in range(S):
        motion = motion + w[:, :, s, None, None] * xf[:, :, s + n_match:s + n_match + n_future]
    return motion.view(B, A, n_future, J, 3).transpose(2, 3)  # (B, A, J, n_future, 3)


@functools.lru_cache(maxsize=32)
def knot_frames(n_frames: int, knots: int) -> Tensor:
    """(knots,) the predicted frame (0-based) each knot falls on or just after: knot k (1-based) at k / knots."""
    return torch.ceil(torch.arange(1, knots + 1, dtype=torch.float64) * n_frames / knots).long() - 1


def stride(fps: float, max_fps: int) -> int:
    s = round(max_fps / fps)
    if s < 1 or abs(s * fps - max_fps) > 1e-6 * max_fps:
        raise ValueError(f"{fps:g} fps does not divide the model's {max_fps} fps time grid")
    return s


def dropout_add(x: Tensor | None, y: Tensor, p: float, training: bool) -> Tensor:
    """``x + dropout(y)`` (``dropout(y)`` when x is None): inverted dropout, each element kept with probability 1 - p.

    On CPU the keep mask is drawn as 32-bit random integers (two per 64-bit draw of torch's generator) compared
    with p * 2**32, so the probability is exact to 2**-32, and the scale and the residual sum are one ``addcmul``:
    about a third of the cost of ``F.dropout``, whose CPU Bernoulli sampler draws element by element and then
    divides and multiplies in two more passes. Other devices use ``F.dropout``."""
    if not training or p <= 0.0:
        return y if x is None else x + y
    if y.device.type != "cpu":
        y = F.dropout(y, p, True)
        return y if x is None else x + y
    n = y.numel()
    bits = torch.empty((n + 1) // 2, dtype=torch.int64, device=y.device).random_(-(2**63), None)  # every 64-bit value
    threshold = min(round(p * 2**32), 2**32 - 1) - 2**31  # int32 r >= threshold with probability 1 - p
    keep = (bits.view(torch.int32)[:n] >= threshold).view(y.shape)
    scale = 1.0 / (1.0 - p)
    return y * keep * scale if x is None else torch.addcmul(x, y, keep, value=scale)


def key_mask(key_ok: Tensor) -> Tensor | None:
    """(N, L) real-key flags -> the (N, 1, 1, L) boolean mask attention broadcasts, or None when every key is real."""
    return None if bool(key_ok.all()) else key_ok[:, None, None, :]


class Block(nn.Module):
    """Pre-LayerNorm transformer layer on packed sequences; padding is a broadcast boolean key mask, never L x L."""

    def __init__(self, d: int, n_heads: int, d_ff: int, dropout: float):
        super().__init__()
        self.n_heads, self.dropout = n_heads, dropout
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        # q and kv stay two modules (the checkpoint keys); a full layer runs them as one (d -> 3d) projection
        self.q, self.kv, self.proj = nn.Linear(d, d), nn.Linear(d, 2 * d), nn.Linear(d, d)
        self.mlp = nn.Sequential(nn.Linear(d, d_ff), nn.ReLU(), nn.Linear(d_ff, d))

    def forward(self, x: Tensor, mask: Tensor | None, n_query: int | None = None) -> Tensor:
        # x (N, L, d); mask (N, 1, 1, L) True = real key, or None; with n_query only the first n_query positions
        # are computed (keys and values from all L) -> (N, n_query, d)
        N, L, d = x.shape
        H, dh = self.n_heads, d // self.n_heads
        h = self.ln1(x)
        if n_query is None:
            w = torch.cat([self.q.weight, self.kv.weight])  # (3d, d): rows q | k | v
            qkv = F.linear(h, w, torch.cat([self.q.bias, self.kv.bias]))  # (N, L, 3d)
            q, k, v = qkv.view(N, L, 3, H, dh).permute(2, 0, 3, 1, 4)  # each (N, H, L, dh)
        else:
            x = x[:, :n_query]
            q = self.q(h[:, :n_query]).view(N, n_query, H, dh).transpose(1, 2)  # (N, H, n_query, dh)
            k, v = self.kv(h).view(N, L, 2, H, dh).permute(2, 0, 3, 1, 4)  # each (N, H, L, dh)
        # no dropout on attention weights: it would force the slow math kernel (residual dropout only)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # (N, H, Lq, dh)
        x = dropout_add(x, self.proj(y.transpose(1, 2).reshape(N, -1, d)), self.dropout, self.training)
        return dropout_add(x, self.mlp(self.ln2(x)), self.dropout, self.training)  # (N, Lq, d)


@dataclass
class AgentTokens:
    """The token slots of one agent in layout order, and what each real agent (row) has in them."""

    typ: Tensor  # (L,) token type
    time: Tensor  # (L,) index on the max_fps grid (obs: counting back from the last observation; future: forward)
    joint: Tensor  # (L,) joint identity: 0..J-1 3D joints, J..2J-1 2D joints, 2J none
    start: dict[int, int]  # first layout position of each type present
    feat: Tensor  # (R, L, f) coordinates, each type in its FEATURE_SLICES columns (f = 18 + 3 history knots
    #               + 3 query knots with pose_retrieval)
    ok: Tensor  # (R, L) bool: the token exists
    motion: Tensor | None = None  # (B, J, knots, 3) the ego's retrieved motion at the knots (pose_retrieval)


@dataclass
class SocialTokens:
    """Trajectory and 3D-pose tokens out of the cross-modality transformer, one row each."""

    h: Tensor  # (n, d)
    row: Tensor  # (n,) agent row
    layout: Tensor  # (n,) layout position


@dataclass
class EgoTokens:
    """The ego's tokens out of the social transformer."""

    h: Tensor  # (B, n_ego, d); with every agent's tokens computed (``every_agent``), (B, Ls, d)
    scene: Tensor  # (m,) scene of each ego token
    pos: Tensor  # (m,) its position in h
    layout: Tensor  # (m,) its layout position
    every: SocialTokens | None = None  # every agent's tokens: row, layout, and position in h (``every_agent``)
    every_pos: Tensor | None = None  # (n,) their positions in h


class MultiTransmotion(nn.Module):
    def __init__(self, cfg: ModelConfig, mask: MaskConfig | None = None):
        super().__init__()
        cfg = cfg.resolved()
        self.cfg, self.mask = cfg, mask or MaskConfig(enabled=False)
        d, J = cfg.d_model, cfg.num_joints
        self.n_obs_grid = math.ceil(cfg.max_obs_seconds * cfg.max_fps)
        self.n_fut_grid = math.ceil(cfg.max_pred_seconds * cfg.max_fps)
        # time tables, one per token type: observed types use an obs table, query types a future table
        sizes = [self.n_fut_grid if t in QUERY_TYPES else self.n_obs_grid for t in range(N_TYPES)]
        self.register_buffer("time_offset", torch.tensor([0] + sizes[:-1]).cumsum(0), persistent=False)
        self.register_buffer("is_social", torch.isin(torch.arange(N_TYPES), torch.tensor(SOCIAL_TYPES)),
                             persistent=False)
        # with pose_history_knots, a 3D-pose token also carries its joint's offsets at the history knots, in columns
        # past the 18 of FEATURE_SLICES
        self.n_history = N_FEATURES + 3 * cfg.pose_history_knots  # the history tokens' columns end here ...
        self.n_features = self.n_history + (3 * cfg.pose_query_knots if cfg.pose_retrieval else 0)  # ... motion's
        self.tokenizer = nn.Linear(self.n_features, d, bias=False)  # modality-specific linears, block-structured
        self.type_emb = nn.Embedding(N_TYPES, d)  # their biases; for query types the learned query vector
        self.time_emb = nn.Embedding(sum(sizes), d)
        self.joint_emb = nn.Embedding(2 * J + 1, d, padding_idx=2 * J)  # 3D joints, 2D joints, none
        self.agent_emb = nn.Embedding(cfg.max_agents, d)  # on trajectory tokens only
        self.cmt = nn.ModuleList(Block(d, cfg.n_heads, cfg.d_ff, cfg.dropout) for _ in range(cfg.cmt_layers))
        self.social = nn.ModuleList(Block(d, cfg.n_heads, cfg.d_ff, cfg.dropout) for _ in range(cfg.social_layers))
        self.ln_f = nn.LayerNorm(d)
        self.traj_head = nn.Linear(d, 2 * cfg.k_modes)
        self.score_head = nn.Linear(d, cfg.k_modes)
        self.pose_head = nn.Linear(d, 3 * max(cfg.pose_query_knots, 1))
        self.motion_gain = nn.Parameter(torch.zeros(cfg.pose_query_knots)) if cfg.pose_retrieval else None
        self._layouts: dict[tuple, tuple[Tensor, Tensor, Tensor]] = {}  # (type, time, joint) per frame setting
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

    def forward(self, b: Batch, inputs: Sequence[str] | None = None, every_agent: bool = False) -> dict[str, Tensor]:
        """The ego's prediction; with ``every_agent`` (a model with ``neighbour_queries``) also every agent's
        trajectory modes from its own queries, in the same pass: "agents_traj" (B, A, Tp, K, 2) in the batch's
        (the ego's) frame, "agents_scores" (B, A, K) and "agents_valid" (B, A)."""
        if every_agent and not self.cfg.neighbour_queries:
            raise ValueError("every agent's prediction needs a model with every agent's queries "
                             "(model.neighbour_queries = true)")
        valid, pose_q = self.token_validity(b, inputs)  # {modality: (B, A, T[, J])}, (B, Tpp, J)
        rows = self.agent_rows(b)  # (R, 2): (scene, agent), ego rows first within each scene
        tokens = self.agent_tokens(b, valid, pose_q, rows)  # slots (L,), features (R, L, 18), exists (R, L)
        social = self.cross_modality(tokens, rows)  # (n, d) trajectory and 3D-pose tokens of every agent
        ego = (self.social_transformer(social, rows, b.size, every_agent=True) if every_agent
               else self.social_transformer(social, rows, b.size))  # (B, n_ego, d)
        out = self.heads(b, tokens, ego, pose_q)
        if every_agent:
            out.update(self.agent_trajectories(b, tokens, ego, rows))
        return out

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

    def agent_rows(self, b: Batch) -> Tensor:
        """(R, 2) (scene, agent) of every real agent; the ego (agent 0) first within its scene."""
        rows = b.agent_mask.nonzero()
        if rows.shape[0] and int(rows[:, 1].max()) >= self.cfg.max_agents:
            raise ValueError(f"{int(rows[:, 1].max()) + 1} agents in a scene, the model has room for "
                             f"{self.cfg.max_agents}")
        return rows

    # ---------------------------------------------------------------- 2. token slots per agent
    def agent_tokens(self, b: Batch, valid: dict[str, Tensor], pose_q: Tensor, rows: Tensor) -> AgentTokens:
        """Slots in layout order [traj obs | traj queries | 3D box | 2D box | 3D pose obs | 3D pose queries | 2D pose
        obs] (pose: frame-major, joint-minor), each real agent's coordinates in them and whether it has the token.
        A segment no agent has a token in (a modality absent, masked whole or left out by ``inputs``) is left out."""
        cfg, J = self.cfg, self.cfg.num_joints
        scene, agent = rows[:, 0], rows[:, 1]
        R, dev = rows.shape[0], b.agent_mask.device
        knots = cfg.pose_query_knots
        n_pq = min(b.pose_pred_frames, 1) if knots else b.pose_pred_frames  # pose query frames per joint
        # a per-joint query carries its joint's last observed value (the reference's "keep padding"; 0 in the
        # displacement representation, the current posture in the root-relative one)
        q_feat = b.x["pose3d"][:, :, -1:] if knots and "pose3d" in b.x else None
        pose_x, pose_ok, n_po = b.x.get("pose3d"), valid.get("pose3d"), b.pose_obs_frames
        motion = None
        if cfg.pose_retrieval and q_feat is not None and pose_ok is not None:
            motion = self.retrieval(pose_x, pose_ok, b)  # (B, A, J, knots, 3)
            gap = q_feat.new_zeros(*q_feat.shape[:-1], self.n_history - N_FEATURES + 2)  # 2D-pose and history columns
            q_feat = torch.cat([q_feat, gap, motion.flatten(-2)[:, :, None]], -1)  # (B, A, 1, J, f - 13)
        if cfg.pose_history_knots and pose_x is not None and pose_ok is not None:
            pose_x, pose_ok = self.pose_history(pose_x, pose_ok, b.fps)  # one token per joint: (B, A, 1, J, f), (B, A, 1, J)
            n_po = 1
        segments = [  # (type, number of frames, features (B, A, frames[, J], f) or None, valid (R, n) or None)
            (TRAJ_OBS, b.obs_frames, b.x["traj"], valid["traj"]),
            (TRAJ_QUERY, b.pred_frames, None, None),
            (BOX3D, b.obs_frames, b.x.get("bbox3d"), valid.get("bbox3d")),
            (BOX2D, b.obs_frames, b.x.get("bbox2d"), valid.get("bbox2d")),
            (POSE3D_OBS, n_po, pose_x, pose_ok),
            (POSE3D_QUERY, n_pq, q_feat, None),
            (POSE2D_OBS, b.pose_obs_frames, b.x.get("pose2d"), valid.get("pose2d")),
        ]
        kept, start, feats, oks = [], {}, [], []
        for typ, frames, x, ok in segments:
            observed = typ in (BOX3D, BOX2D, POSE3D_OBS, POSE2D_OBS)
            if typ in (TRAJ_OBS, TRAJ_QUERY) and not cfg.predict_traj:
                continue
            if frames == 0 or (observed and (x is None or ok is None or not bool(ok.any()))):
                continue
            if typ == POSE3D_QUERY and not bool(pose_q.any()):
                continue
            n = frames * (J if typ >= POSE3D_OBS else 1)
            kept.append(typ)
            start[typ] = sum(f.shape[1] for f in feats)
            if x is None:
                feats.append(torch.zeros(R, n, self.n_features, device=dev))
            else:
                lo, hi = FEATURE_SLICES[POSE3D_OBS if typ == POSE3D_QUERY else typ]
                if typ == POSE3D_OBS and n_po != b.pose_obs_frames:  # history tokens: 3D pose columns onwards
                    hi = self.n_history
                elif typ == POSE3D_QUERY and motion is not None:  # ... and the retrieved motion after them
                    hi = self.n_features
                feats.append(F.pad(x[scene, agent].reshape(R, n, hi - lo), (lo, self.n_features - hi)))
            if typ == TRAJ_QUERY:  # every agent's, or the ego's alone (model.neighbour_queries = false)
                oks.append(((agent == 0) | cfg.neighbour_queries)[:, None].expand(R, n))
            elif typ == POSE3D_QUERY:  # ego only
                oks.append((agent == 0)[:, None] & pose_q[scene, :n_pq].reshape(R, n))
            else:
                oks.append(ok[scene, agent].reshape(R, n))
        typ_l, time_l, joint_l = self._layout(tuple(kept), b, n_po, n_pq, dev)
        return AgentTokens(typ_l, time_l, joint_l, start, torch.cat(feats, 1), torch.cat(oks, 1),
                           motion[:, 0] if motion is not None else None)

    def _layout(self, kept: tuple[int, ...], b: Batch, n_po: int, n_pq: int,
                dev: torch.device) -> tuple[Tensor, Tensor, Tensor]:
        """(type, time, joint) (L,) of the kept segments (``n_po`` / ``n_pq`` 3D-pose observation / query frames);
        they depend only on the frame setting, so they are built once per setting and device and reused."""
        key = (kept, b.obs_frames, b.pred_frames, b.pose_obs_frames, n_po, n_pq, float(b.fps), str(dev))
        if key not in self._layouts:
            cfg, J = self.cfg, self.cfg.num_joints
            obs_t, fut_t = grid_indices(b.obs_frames, b.pred_frames, b.fps, cfg.max_fps)
            pobs_t, pfut_t = grid_indices(b.pose_obs_frames, n_pq, b.fps, cfg.max_fps)
            p3obs_t = grid_indices(n_po, 0, b.fps, cfg.max_fps)[0]
            if (b.obs_frames and int(obs_t[0]) >= self.n_obs_grid) or (b.pred_frames and int(fut_t[-1]) >= self.n_fut_grid):
                raise ValueError(f"{b.obs_frames} observed / {b.pred_frames} predicted frames at {b.fps:g} fps exceed "
                                 f"the model's time tables ({cfg.max_obs_seconds:g} s / {cfg.max_pred_seconds:g} s)")
            joints, none = torch.arange(J), 2 * J
            parts = {  # type -> (time (n,), joint (n,))
                TRAJ_OBS: (obs_t, torch.full_like(obs_t, none)),
                TRAJ_QUERY: (fut_t, torch.full_like(fut_t, none)),
                BOX3D: (obs_t, torch.full_like(obs_t, none)),
                BOX2D: (obs_t, torch.full_like(obs_t, none)),
                POSE3D_OBS: (p3obs_t.repeat_interleave(J), joints.repeat(n_po)),
                POSE3D_QUERY: (pfut_t.repeat_interleave(J), joints.repeat(n_pq)),
                POSE2D_OBS: (pobs_t.repeat_interleave(J), J + joints.repeat(b.pose_obs_frames)),
            }
            typ = torch.cat([torch.full((parts[t][0].numel(),), t) for t in kept])
            time = torch.cat([parts[t][0] for t in kept])
            joint = torch.cat([parts[t][1] for t in kept])
            if len(self._layouts) >= 64:  # a handful of frame settings in practice; never grows without bound
                self._layouts.clear()
            self._layouts[key] = (typ.to(dev), time.to(dev), joint.to(dev))
        return self._layouts[key]

    def retrieval(self, x: Tensor, ok: Tensor, b: Batch) -> Tensor:
        """``model.pose_retrieval``: each agent's retrieved motion (:func:`retrieved_motion`, over its last
        :data:`RETRIEVAL_SECONDS`) at the query knots, (B, A, J, knots, 3). A missing joint counts as its last
        position, as in :meth:`pose_history`."""
        filled = torch.where(ok[..., None], x, x[:, :, -1:])
        n_match = max(1, round(RETRIEVAL_SECONDS * b.fps))
        motion = retrieved_motion(filled, n_match, b.pose_pred_frames)  # (B, A, J, Tpp, 3)
        return motion[:, :, :, knot_frames(b.pose_pred_frames, self.cfg.pose_query_knots).to(x.device)]

    def pose_history(self, x: Tensor, ok: Tensor, fps: float) -> tuple[Tensor, Tensor]:
        """One token per joint from the observed 3D pose x (B, A, Tpo, J, 3), ok (B, A, Tpo, J): features
        [last observed position (3) | 0, 0 (the 2D-pose columns) | its mean velocities since the history knots
        (3 N)] (B, A, 1, J, 5 + 3 N), and whether the joint is seen at the last observed frame (B, A, 1, J). A frame
        where the joint is missing counts as its last position (offset 0). Each offset from the last position is
        divided by its time back (m/s): the knots near the present, whose offsets are millimetres, then reach the
        tokenizer at the scale of the positions."""
        last = x[:, :, -1]  # (B, A, J, 3)
        filled = torch.where(ok[..., None], x, last[:, :, None])
        knots = self.cfg.pose_history_knots
        w = history_weights(x.shape[2], knots).to(x)  # (N, Tpo)
        off = torch.einsum("nt,batjc->bajnc", w, filled) - last[:, :, :, None]  # (B, A, J, N, 3)
        seconds = history_frames_back(x.shape[2], knots).clamp(min=1e-6).to(x) / fps  # (N,)
        off = off / seconds[:, None]
        gap = last.new_zeros(*last.shape[:-1], 2)
        return torch.cat([last, gap, off.flatten(-2)], -1)[:, :, None], ok[:, :, -1:]

    # ---------------------------------------------------------------- 3. cross-modality transformer, per agent
    def cross_modality(self, tok: AgentTokens, rows: Tensor) -> SocialTokens:
        """Embed each agent's existing tokens, packed (existing first, layout order kept) per bucket of agents with
        similar token counts (a trajectory-only neighbour is not padded to the ego's pose length), run the CMT, and
        keep the trajectory and 3D-pose tokens."""
        agent, dev = rows[:, 1], rows.device
        pos = self.positional(tok.typ, tok.time, tok.joint)  # (L, d), once per layout position
        is_traj = ((tok.typ == TRAJ_OBS) | (tok.typ == TRAJ_QUERY))[:, None]  # (L, 1)
        counts = tok.ok.sum(1)  # (R,)
        hs, tok_rows, layouts = [], [], []
        for grp in self._buckets(counts):
            n, Lg = grp.numel(), int(counts[grp].max())
            order = torch.argsort((~tok.ok[grp]).to(torch.int8), dim=1, stable=True)[:, :Lg]  # (n, Lg) layout pos
            key_ok = torch.arange(Lg, device=dev)[None, :] < counts[grp, None]  # (n, Lg)
            f = torch.gather(tok.feat[grp], 1, order[..., None].expand(n, Lg, self.n_features))  # (n, Lg, f)
            h = self.tokenizer(f) + pos[order] + is_traj[order] * self.agent_emb(agent[grp])[:, None, :]  # (n, Lg, d)
            h = dropout_add(None, h, self.cfg.dropout, self.training)
            mask = key_mask(key_ok)
            for blk in self.cmt:
                h = blk(h, mask)
            social = key_ok & self.is_social[tok.typ[order]]  # trajectory and 3D-pose tokens go on
            hs.append(h[social])
            tok_rows.append(grp[:, None].expand(n, Lg)[social])
            layouts.append(order[social])
        return SocialTokens(torch.cat(hs), torch.cat(tok_rows), torch.cat(layouts))

    def _buckets(self, counts: Tensor) -> list[Tensor]:
        """Row indices grouped by similar token count (sorted; a new group when the count grows past 1.5x the
        group's smallest), so padding inside a group stays small. One group when everything is alike."""
        srt = torch.argsort(counts)
        c = counts[srt].tolist()
        groups, start = [], 0
        for i in range(1, len(c) + 1):
            if i == len(c) or c[i] > 1.5 * c[start] + 8:
                groups.append(srt[start:i])
                start = i
        return groups

    # ---------------------------------------------------------------- 4. social transformer, per scene
    def social_transformer(self, st: SocialTokens, rows: Tensor, B: int, every_agent: bool = False) -> EgoTokens:
        """One sequence per scene, ordered by (agent, layout position) so that its ego's tokens come first; the last
        layer computes only those (keys and values from the whole scene), or every token with ``every_agent``."""
        scene, agent, dev = rows[:, 0], rows[:, 1], rows.device
        srt = torch.argsort(st.row * (st.layout.max() + 1) + st.layout)  # by (scene, agent, layout position)
        h, row, layout = st.h[srt], st.row[srt], st.layout[srt]
        tok_scene = scene[row]
        per_scene = torch.bincount(tok_scene, minlength=B)  # (B,)
        pos = torch.arange(h.shape[0], device=dev) - (per_scene.cumsum(0) - per_scene)[tok_scene]  # place in scene
        Ls = int(per_scene.max())
        s = h.new_zeros(B, Ls, h.shape[1])
        s[tok_scene, pos] = h  # (B, Ls, d)
        mask = key_mask(torch.arange(Ls, device=dev)[None, :] < per_scene[:, None])
        ego = agent[row] == 0
        n_ego = int(torch.bincount(tok_scene[ego], minlength=B).max())
        for i, blk in enumerate(self.social):
            s = blk(s, mask, n_query=n_ego if i == len(self.social) - 1 and not every_agent else None)
        every = SocialTokens(h[:0], row, layout) if every_agent else None
        return EgoTokens(self.ln_f(s), tok_scene[ego], pos[ego], layout[ego], every, pos if every_agent else None)

    # ---------------------------------------------------------------- 5. heads on the ego's query tokens
    def heads(self, b: Batch, tok: AgentTokens, ego: EgoTokens, pose_q: Tensor) -> dict[str, Tensor]:
        """{"traj": (B, Tp, K, 2), "scores": (B, K)}, plus "pose" (B, Tpp, J, 3) and "pose_valid" (B, Tpp, J)."""
        out = self._trajectory(b, tok, ego)
        if b.pose_pred_frames > 0:
            out["pose"] = self._pose(b, tok, ego)
            out["pose_valid"] = pose_q  # which joints were predicted
        return out

    def _trajectory(self, b: Batch, tok: AgentTokens, ego: EgoTokens) -> dict[str, Tensor]:
        cfg, B, Tp = self.cfg, b.size, b.pred_frames
        if not cfg.predict_traj:  # a pose-only model: every mode is the constant-velocity extrapolation
            traj = constant_velocity(b)[:, :, None, :].expand(B, Tp, cfg.k_modes, 2)
            return {"traj": traj, "scores": traj.new_zeros(B, cfg.k_modes)}
        q = tok.typ[ego.layout] == TRAJ_QUERY
        step = ego.layout[q] - tok.start.get(TRAJ_QUERY, 0)
        traj_h = ego.h.new_zeros(B, Tp, ego.h.shape[-1])
        traj_h[ego.scene[q], step] = ego.h[ego.scene[q], ego.pos[q]]  # (B, Tp, d)
        traj = self.traj_head(traj_h).view(B, Tp, cfg.k_modes, 2)  # (B, Tp, K, 2)
        if cfg.cv_anchor:  # the modes are offsets from the constant-velocity extrapolation of the ego
            traj = traj + constant_velocity(b)[:, :, None, :]
        return {"traj": traj, "scores": self.score_head(traj_h.mean(1))}  # scores (B, K)

    def agent_trajectories(self, b: Batch, tok: AgentTokens, ego: EgoTokens, rows: Tensor) -> dict[str, Tensor]:
        """Every agent's K trajectory modes from its own trajectory queries (``every_agent``), as the ego's are
        made (:meth:`_trajectory`), each anchored on its own constant velocity: {"agents_traj" (B, A, Tp, K, 2),
        "agents_scores" (B, A, K), "agents_valid" (B, A)}, in the batch's frame. The ego's row is the ego's."""
        cfg, (B, A), Tp = self.cfg, b.agent_mask.shape, b.pred_frames
        every, pos = ego.every, ego.every_pos
        assert every is not None and pos is not None
        R, K = rows.shape[0], cfg.k_modes
        q = tok.typ[every.layout] == TRAJ_QUERY
        h = ego.h.new_zeros(R, Tp, ego.h.shape[-1])
        r = every.row[q]
        h[r, every.layout[q] - tok.start.get(TRAJ_QUERY, 0)] = ego.h[rows[r, 0], pos[q]]  # (R, Tp, d)
        traj = self.traj_head(h).view(R, Tp, K, 2)
        if cfg.cv_anchor:
            traj = traj + velocity_extrapolation(b.x["traj"][rows[:, 0], rows[:, 1]],
                                                 b.valid["traj"][rows[:, 0], rows[:, 1]], Tp)[:, :, None]
        out_traj = traj.new_zeros(B, A, Tp, K, 2)
        out_traj[rows[:, 0], rows[:, 1]] = traj
        scores = traj.new_zeros(B, A, K)
        scores[rows[:, 0], rows[:, 1]] = self.score_head(h.mean(1))
        has = torch.zeros(B, A, dtype=torch.bool, device=traj.device)
        has[rows[:, 0], rows[:, 1]] = torch.zeros(R, dtype=torch.bool, device=traj.device).index_fill_(0, r, True)
        return {"agents_traj": out_traj, "agents_scores": scores, "agents_valid": has}

    def _pose(self, b: Batch, tok: AgentTokens, ego: EgoTokens) -> Tensor:
        B, Tpp, J, knots = b.size, b.pose_pred_frames, self.cfg.num_joints, self.cfg.pose_query_knots
        q = tok.typ[ego.layout] == POSE3D_QUERY
        k_idx = ego.layout[q] - tok.start.get(POSE3D_QUERY, 0)  # frame-major, joint-minor
        h = ego.h[ego.scene[q], ego.pos[q]]  # (m, d)
        if knots:  # per joint: offsets at the knots -> every predicted frame, plus the last observed pose
            coef = ego.h.new_zeros(B, J, knots, 3)
            coef[ego.scene[q], k_idx] = self.pose_head(h).view(-1, knots, 3)
            if tok.motion is not None:  # the retrieved motion, as far as the training trusts it
                coef = coef + self.motion_gain[:, None] * tok.motion
            last = b.x["pose3d"][:, 0, -1] if "pose3d" in b.x else ego.h.new_zeros(B, J, 3)  # zeros where absent
            return torch.einsum("tk,bjkc->btjc", knot_weights(Tpp, knots).to(ego.h), coef) + last[:, None]
        pose = ego.h.new_zeros(B, Tpp * J, 3)
        pose[ego.scene[q], k_idx] = self.pose_head(h)
        return pose.view(B, Tpp, J, 3)

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())
