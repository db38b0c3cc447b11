"""Step ordering as a travelling-salesman path: local search, the choice among equivalent joint
solutions, and lower bounds. Topology-free: it sees configurations and a motion model only.

The graph. A *node* is a set of steps with the same joint solutions (steps that differ only in
the LED switched on are captured one after the other without a move); it has one or more
candidate configurations (:mod:`rig.ik`). The path starts at the rig's home configuration and
visits every node once; it does not return. The edge cost is the transition time of
:class:`rig.motion.RigMotion`, raised to ``floor_s`` (the time the camera needs before the next
exposure when capture overlaps the move, see :mod:`acquisition.planner`).

Search. (1) Each node gets a representative candidate (the one nearest home) and the order is
optimised on the representatives with the periodic joints taken the short way round: a
nearest-neighbour path improved by 2-opt and Or-opt (segments of 1-3 nodes, both orientations)
restricted to each node's ``K_NEIGHBOURS`` nearest nodes, with a queue of nodes to look at
("don't-look bits"), then iterated local search: a random local double-bridge kick, re-optimise
around it, keep it if the path got shorter. (2) For that order, the best candidate of every node
is chosen exactly (dynamic programming over the candidates, the real turn counts and limits),
free families (the view pole) slid to their best point, and joints that may stay where they are
left there. (3) The representatives become the chosen candidates and (1)-(2) repeat while the
work budget lasts; the best exact path wins.

Large graphs (more than ``DENSE_MAX`` nodes: the Bonn 81 x 81 night). The best-pair metric is
optimistic there (each edge picks its own candidates; "may stay" joints and free families cost
nothing; the short way round ignores the limits of a joint with little more than one turn), and
the real path through the same order is about 10 % longer. So the search works in a
*realisation* (:class:`ConfigMetric`): every node at one configuration, exact transition times.
It starts with every node at its candidate nearest home and the greedy edge matching on each
node's nearest nodes (fragments joined end to nearest end), runs the same 2-opt / Or-opt with the
work queue and the kicks in that metric, and every ``REALISE_EVERY`` of the budget hands the
order to the exact assignment, whose configurations become the next realisation (the nodes it
moved are looked at again). Neighbour lists come from a KD-tree on the configurations.

Budget. The work is counted in node evaluations (``WORK_PER_SECOND`` of them per second of
``budget_s``, ``LARGE_WORK_PER_SECOND`` on large graphs, where an exact assignment counts by its
size; measured on a 2-core machine), so a given seed and budget always give the same plan; a
wall-clock guard (``GUARD_FACTOR`` times the budget) stops a much slower machine, and the plan
then says so. (The guard counts CPU seconds of this process, so a machine shared with
other work does not cut the search short.)

Lower bounds (all on the same graph, every candidate and turn count relaxed to the short way
round, free families to the joints they do not move): each node is entered once, at least at its
cheapest way in (``entering``), each node but the last is left once (``leaving``), and for up to
``DENSE_MAX`` nodes the Held-Karp 1-tree bound with subgradient optimisation of the node
penalties (M. Held, R. M. Karp, "The traveling-salesman problem and minimum spanning trees",
Operations Research 18, 1970), for a path from home with a free end; above that the minimum
spanning tree over home and the nodes (``tree``), on a sparse graph of lower edge weights
(:func:`_sparse_edges`).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

K_NEIGHBOURS = 8
DENSE_MAX = 900
WORK_PER_SECOND = 1500.0
GUARD_FACTOR = 3.0
HK_ITERATIONS = 120


@dataclass
class Graph:
    """Nodes with their candidate configurations."""

    motion: object                   # rig.motion.RigMotion
    home: np.ndarray                 # (J,)
    cands: list[np.ndarray]          # per node (K_i, J); NaN: the joint may stay where it is
    coefs: list[np.ndarray]          # per node (K_i, J): free-family direction (zeros: none)
    floor_s: float = 0.0             # minimum cost of an edge between two nodes (not from home)

    @property
    def n(self) -> int:
        return len(self.cands)


@dataclass
class Tour:
    order: list[int]                 # node indices in visiting order
    configs: np.ndarray              # (n, J) realised configuration of each node, in visiting order
    cost_s: float                    # exact path cost (floors included)
    stats: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------- costs
def _edge(g: Graph, a: np.ndarray, b: np.ndarray, periodic: bool = False) -> np.ndarray:
    return np.maximum(g.motion.cost(a, b, periodic=periodic), g.floor_s)


def path_cost(g: Graph, configs: np.ndarray) -> float:
    """Exact cost of visiting ``configs`` (n, J, realised, no NaN) in order from home."""
    if len(configs) == 0:
        return 0.0
    first = float(g.motion.cost(g.home, configs[0]))
    rest = _edge(g, configs[:-1], configs[1:]).sum() if len(configs) > 1 else 0.0
    return first + float(rest)


def realise(prev: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """A candidate's NaN joints take the previous configuration's values (they stay put)."""
    return np.where(np.isnan(cand), prev, cand)


# ---------------------------------------------------------------------------- exact assignment
def assign(g: Graph, order: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """For a fixed order, the best candidate of every node (dynamic programming over candidates
    with the exact cost), free families slid between their neighbours; returns (chosen candidate
    index per position, realised configurations (n, J))."""
    n = len(order)
    if n == 0:
        return np.zeros(0, int), np.zeros((0, len(g.home)))
    m = g.motion
    prev_pts = g.home[None, :]
    acc = np.zeros(1)
    back = []
    for pos, u in enumerate(order):
        C = g.cands[u]
        c = m.cost(prev_pts[:, None, :], C[None, :, :])
        if pos > 0:
            c = np.maximum(c, g.floor_s)
        tot = acc[:, None] + c
        arg = np.argmin(np.round(tot, 9), axis=0)      # ties (1e-9 s) to the first, whatever the float noise
        back.append(arg)
        acc = tot[arg, np.arange(len(C))]
        # NaN joints propagate as "stay": the predecessor's values (its best path's)
        prev_pts = np.where(np.isnan(C), prev_pts[arg], C)
    choice = np.zeros(n, int)
    choice[-1] = int(np.argmin(acc))
    for pos in range(n - 1, 0, -1):
        choice[pos - 1] = back[pos][choice[pos]]
    configs = np.zeros((n, len(g.home)))
    prev = g.home
    for pos, u in enumerate(order):
        prev = configs[pos] = realise(prev, g.cands[u][choice[pos]])
    _slide(g, order, choice, configs)
    return choice, configs


def _slide(g: Graph, order, choice, configs) -> None:
    """Slide every free-family node to its best point between its (realised) neighbours."""
    from btfrig.rig.ik import slide_free

    n = len(order)
    for pos, u in enumerate(order):
        coef = g.coefs[u][choice[pos]]
        if not np.any(coef):
            continue
        prev = configs[pos - 1] if pos > 0 else g.home
        nxt = configs[pos + 1] if pos + 1 < n else None
        cand = g.cands[u][choice[pos]]
        pt = slide_free(g.motion, prev, np.where(np.isnan(cand), prev, cand), coef, nxt)
        configs[pos] = pt
        # joints that stay put follow the new values
        q = pos + 1
        while q < n and np.any(np.isnan(g.cands[order[q]][choice[q]])):
            configs[q] = realise(configs[q - 1], g.cands[order[q]][choice[q]])
            q += 1


# ---------------------------------------------------------------------------- neighbour lists
def _scaled(g: Graph, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates in seconds at cruise speed (a lower bound of the time per joint) and the
    periodic box sizes for a KD-tree (L-infinity in these coordinates <= the transition time)."""
    m = g.motion
    X = np.nan_to_num(P - m.lo, nan=0.0) / m.v
    span = (m.hi - m.lo) / m.v
    box = np.where(m.periodic, 360.0 / m.v, 2.0 * span + 1.0)
    return np.mod(X, box), box


# ---------------------------------------------------------------------------- local search
class _Path:
    """An open path over nodes 0..N-1 plus home (index N) fixed at position 0, with the node
    metric ``metric(a, b)`` (arrays of node indices -> costs)."""

    def __init__(self, metric, N: int, order: np.ndarray):
        self.metric = metric
        self.N = N
        self.t = np.concatenate([[self.N], np.asarray(order, int)])
        self.pos = np.empty(self.N + 1, int)
        self.pos[self.t] = np.arange(self.N + 1)
        self.sc = np.zeros(self.N + 1)
        self._refresh(0, self.N)

    def d(self, a, b) -> np.ndarray:
        return self.metric(np.asarray(a, int), np.asarray(b, int))

    def _refresh(self, lo: int, hi: int) -> None:
        lo, hi = max(lo, 0), min(hi, self.N)
        self.pos[self.t[lo:hi + 1]] = np.arange(lo, hi + 1)
        a = max(lo - 1, 0)
        b = min(hi, self.N - 1)
        if b >= a:
            self.sc[a:b + 1] = self.d(self.t[a:b + 1], self.t[a + 1:b + 2])
        self.sc[self.N] = 0.0

    def length(self) -> float:
        return float(self.sc[:self.N].sum())

    def order(self) -> np.ndarray:
        return self.t[1:].copy()

    # -- moves
    def reverse(self, p: int, q: int) -> None:
        """Reverse positions p..q (1 <= p <= q)."""
        self.t[p:q + 1] = self.t[p:q + 1][::-1]
        self._refresh(p, q)

    def move_segment(self, s0: int, s1: int, j: int, after: bool, flip: bool) -> None:
        seg = self.t[s0:s1 + 1]
        if flip:
            seg = seg[::-1]
        rest = np.concatenate([self.t[:s0], self.t[s1 + 1:]])
        jr = j if j < s0 else j - (s1 - s0 + 1)
        at = jr + 1 if after else jr
        self.t = np.concatenate([rest[:at], seg, rest[at:]])
        lo = min(s0, at)
        hi = max(s1, at + (s1 - s0))
        self._refresh(lo, hi)

    # -- one node's best improving move
    def improve(self, a: int, nb: np.ndarray, nbd: np.ndarray) -> list[int] | None:
        if len(nb) == 0:
            return None
        N, t, pos, sc = self.N, self.t, self.pos, self.sc
        i = int(pos[a])
        j = pos[nb]
        best_gain, best = 1e-9, None
        # 2-opt, successor form: new edges (a, c), (a+, c+)
        p, q = np.minimum(i, j), np.maximum(i, j)
        ok = q > p + 1
        tp1 = t[np.minimum(p + 1, N)]
        tq1 = t[np.minimum(q + 1, N)]
        # 2-opt, predecessor form: new edges (a, c), (a-, c-) (neither may be home)
        okp = (p >= 1) & (q > p + 1)
        tpm = t[np.maximum(p - 1, 0)]
        tqm = t[np.maximum(q - 1, 0)]
        # Or-opt: segments with a at one end
        segs = []
        for L in (1, 2, 3):
            if i + L - 1 <= N and i >= 1:
                segs.append((i, i + L - 1, True))          # a first
            if i - L + 1 >= 1 and L > 1:
                segs.append((i - L + 1, i, False))         # a last
        pa, pb = [tp1, tpm], [tq1, tqm]
        for s0, s1, _ in segs:
            pa.append(np.array([t[s0 - 1]]))
            pb.append(np.array([t[min(s1 + 1, N)]]))
            other = t[s1] if t[s0] == a else t[s0]
            pa.append(np.full(len(nb), other))
            pb.append(t[np.minimum(j + 1, N)])
            pa.append(np.full(len(nb), other))
            pb.append(t[np.maximum(j - 1, 0)])
        sizes = [len(x) for x in pa]
        D = self.d(np.concatenate(pa), np.concatenate(pb))
        parts = np.split(D, np.cumsum(sizes)[:-1])
        d_succ = np.where(q == N, 0.0, parts[0])
        gain = sc[p] + sc[q] - nbd - d_succ
        gain = np.where(ok, gain, -np.inf)
        k = int(np.argmax(gain))
        if gain[k] > best_gain:
            best_gain, best = gain[k], ("rev", int(p[k]) + 1, int(q[k]))
        gainp = sc[np.maximum(p - 1, 0)] + sc[np.maximum(q - 1, 0)] - parts[1] - nbd
        gainp = np.where(okp, gainp, -np.inf)
        k = int(np.argmax(gainp))
        if gainp[k] > best_gain:
            best_gain, best = gainp[k], ("rev", int(p[k]), int(q[k]) - 1)
        for si, (s0, s1, a_first) in enumerate(segs):
            d_close, d_after, d_before = parts[2 + 3 * si], parts[3 + 3 * si], parts[4 + 3 * si]
            rg = sc[s0 - 1] + sc[s1] - (0.0 if s1 == N else d_close[0])
            after_ok = (j < s0 - 1) | (j > s1)
            add_after = nbd + np.where(j == N, 0.0, d_after) - sc[j]
            g_after = np.where(after_ok, rg - add_after, -np.inf)
            before_ok = (j >= 1) & ((j < s0) | (j > s1 + 1))
            add_before = d_before + nbd - sc[np.maximum(j - 1, 0)]
            g_before = np.where(before_ok, rg - add_before, -np.inf)
            k = int(np.argmax(g_after))
            if g_after[k] > best_gain:
                # after c: c -> a ... other -> c+; the segment is flipped when a is its last node
                best_gain, best = g_after[k], ("seg", s0, s1, int(j[k]), True, not a_first)
            k = int(np.argmax(g_before))
            if g_before[k] > best_gain:
                best_gain, best = g_before[k], ("seg", s0, s1, int(j[k]), False, a_first)
        if best is None:
            return None
        if best[0] == "rev":
            _, lo, hi = best
            touched = [t[lo - 1], t[lo], t[hi], t[min(hi + 1, N)]]
            self.reverse(lo, hi)
        else:
            _, s0, s1, jj, after, flip = best
            touched = [t[s0 - 1], t[s0], t[s1], t[min(s1 + 1, N)], t[jj], t[min(jj + 1, N)], t[max(jj - 1, 0)]]
            self.move_segment(s0, s1, jj, after, flip)
        return [int(x) for x in touched]


def _local_search(path: _Path, nb, nbd, queue: deque, inq: np.ndarray, work: list, limit: int, deadline: float) -> None:
    while queue and work[0] < limit:
        a = queue.popleft()
        inq[a] = False
        work[0] += 1
        touched = path.improve(a, nb[a], nbd[a])
        if touched:
            for x in touched + [a]:
                if not inq[x]:
                    inq[x] = True
                    queue.append(x)
        # every 16 steps: one improve costs milliseconds where nodes have many candidates (a rig
        # of manual joints, free families at the poles: a Bonn night on KTH-TIPS' chain), and 256
        # of them ran 1.3 s past the plan's deadline
        if (work[0] & 15) == 0 and time.process_time() > deadline:
            work.append("wall clock")
            return


def _iterate(path: _Path, nb, nbd, rng: np.random.Generator, work: list, limit: int, deadline: float,
             stats: dict, judge) -> None:
    """Iterated local search: a kick, the local search around it, kept if ``judge()`` (the
    path's cost) went down, else undone; until the work limit."""
    n = path.N
    cur = judge()
    while n >= 5 and work[0] < limit and "wall clock" not in work:
        if time.process_time() > deadline:          # (local searches shorter than 16 steps never look)
            work.append("wall clock")
            break
        saved_t = path.t.copy()
        touched = _kick(path, rng)
        stats["kicks"] += 1
        work[0] += 1
        queue = deque(touched)
        inq = np.zeros(n + 1, bool)
        inq[touched] = True
        _local_search(path, nb, nbd, queue, inq, work, limit, deadline)
        new = judge()
        if new < cur - 1e-9:
            cur = new
            stats["accepted"] += 1
        else:
            path.t = saved_t
            path._refresh(0, n)


def _kick(path: _Path, rng: np.random.Generator) -> list[int]:
    """A double bridge on a window of the path: segments B and C of A B C D swapped."""
    N = path.N
    if N < 5:
        return []
    w = min(N, 30)
    s = int(rng.integers(1, N - w + 2))
    cuts = np.sort(rng.choice(np.arange(s + 1, s + w), size=3, replace=False))
    i, j, k = (int(x) for x in cuts)
    t = path.t
    touched = [int(x) for x in (t[s], t[i - 1], t[i], t[j - 1], t[j], t[k - 1], t[min(k, N)])]
    path.t = np.concatenate([t[:i], t[j:k], t[i:j], t[k:]])
    path._refresh(i - 1, k)
    return touched


class NodeMetric:
    """Node-to-node cost for the order search: the least transition time between any of the two
    nodes' candidates, periodic joints the short way round (every turn count is one point), raised
    to the graph's floor except from home. Index ``n`` is home. Dense (a matrix) for up to
    ``DENSE_MAX`` nodes, evaluated on demand above."""

    def __init__(self, g: Graph):
        self.g = g
        n = g.n
        m = g.motion
        dense = n + 1 <= DENSE_MAX + 1
        pts = []
        for C, F in zip(g.cands, g.coefs):
            if not dense:
                # a free family counts as "its moving joints cost nothing" (few such nodes)
                C = np.where(F != 0, np.nan, C)
            X = np.where(m.periodic, np.mod(C, 360.0), C)
            key = np.round(np.nan_to_num(X, nan=1e9), 6)
            _, first = np.unique(key, axis=0, return_index=True)
            pts.append(C[np.sort(first)])
        K = max((len(p) for p in pts), default=1)
        J = len(g.home)
        self.Q = np.zeros((n + 1, K, J))
        self.valid = np.zeros((n + 1, K), bool)
        for u, p in enumerate(pts):
            self.Q[u, :len(p)] = p
            self.Q[u, len(p):] = p[0]
            self.valid[u, :len(p)] = True
        self.Q[n, :] = g.home
        self.valid[n, 0] = True
        self.D = None
        if dense:
            idx = np.arange(n + 1)
            self.D = np.vstack([self._eval(np.full(n + 1, a), idx) for a in range(n + 1)])

    def _eval(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        c = self.g.motion.cost(self.Q[a][:, :, None, :], self.Q[b][:, None, :, :], periodic=True)
        ok = self.valid[a][:, :, None] & self.valid[b][:, None, :]
        c = np.where(ok, c, np.inf).min(axis=(1, 2))
        home = (a == self.g.n) | (b == self.g.n)
        return np.where(home, c, np.maximum(c, self.g.floor_s))

    def __call__(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        if self.D is not None:
            return self.D[a, b]
        a, b = np.broadcast_arrays(np.asarray(a, int), np.asarray(b, int))
        return self._eval(a.reshape(-1), b.reshape(-1)).reshape(a.shape)

    def neighbours(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` nearest other nodes of every node and of home (row n); never home itself."""
        n = self.g.n
        k = max(1, min(k, n - 1)) if n > 1 else 0
        if k == 0:
            return np.zeros((n + 1, 0), int), np.zeros((n + 1, 0))
        if self.D is not None:
            D = self.D[:n, :n].copy()
            D[np.arange(n), np.arange(n)] = np.inf
            idx = np.argsort(D, axis=1, kind="stable")[:, :k]
        else:
            from scipy.spatial import cKDTree

            P = self.Q[:n].reshape(-1, self.Q.shape[2])
            owner = np.repeat(np.arange(n), self.Q.shape[1])
            keep = self.valid[:n].reshape(-1)
            P, owner = P[keep], owner[keep]
            X, box = _scaled(self.g, P)
            tree = cKDTree(X, boxsize=box)
            q = min(len(P), 3 * k + self.Q.shape[1])
            _, pre = tree.query(X, k=q, p=np.inf)
            cand = owner[np.where(pre >= len(P), 0, pre)]
            pa = np.repeat(owner, cand.shape[1])
            pb = cand.reshape(-1)
            keep = pa != pb
            key = np.unique(pa[keep] * (n + 1) + pb[keep])
            pa, pb = key // (n + 1), key % (n + 1)
            d = self._eval(pa, pb)
            o = np.lexsort((d, pa))
            pa, pb, d = pa[o], pb[o], d[o]
            start = np.searchsorted(pa, np.arange(n))
            rank = np.arange(len(pa)) - start[pa]
            take = rank < k
            idx = np.full((n, k), -1, int)
            idx[pa[take], rank[take]] = pb[take]
            idx = np.where(idx < 0, (np.arange(n)[:, None] + 1) % n, idx)
        hd = self(np.full(n, n), np.arange(n))
        idx = np.vstack([idx, np.argsort(hd, kind="stable")[:k][None, :]])
        dist = self(np.repeat(np.arange(n + 1), k).reshape(n + 1, k), idx)
        return idx, dist


EXACT_ILS_MAX = 400           # up to this many nodes, kicks are judged by the exact assignment


EXACT_POLISH_MAX = 12         # up to this many nodes, a last pass judges every move exactly


def _polish(g: Graph, order: list[int], work: list, limit: int) -> list[int]:
    """Every reversal and every single-node move, judged by the exact cost (small graphs: the
    search's metric takes each edge's best candidates independently)."""
    def cost(o):
        work[0] += 1
        return path_cost(g, assign(g, o)[1])

    best = cost(order)
    improved = True
    while improved and work[0] < limit:
        improved = False
        n = len(order)
        moves = [order[:i] + order[i:j + 1][::-1] + order[j + 1:] for i in range(n) for j in range(i + 1, n)]
        for i in range(n):
            rest = order[:i] + order[i + 1:]
            moves += [rest[:j] + [order[i]] + rest[j:] for j in range(n) if j != i]
        for o in moves:
            c = cost(o)
            if c < best - 1e-9:
                best, order, improved = c, o, True
                break
    return order


def _nn_path(metric: NodeMetric, n: int, nb: np.ndarray) -> np.ndarray:
    left = np.ones(n, bool)
    order = np.empty(n, int)
    cur = int(np.argmin(metric(np.full(n, n), np.arange(n))))
    for k in range(n):
        order[k] = cur
        left[cur] = False
        if k == n - 1:
            break
        cand = nb[cur][left[nb[cur]]] if nb.shape[1] else nb[cur]
        if len(cand):
            cur = int(cand[0])
        else:
            rest = np.flatnonzero(left)
            cur = int(rest[np.argmin(metric(np.full(len(rest), cur), rest))])
    return order


LARGE_WORK_PER_SECOND = 2000.0   # node evaluations per second on a large graph (2-core machine)
REALISE_EVERY = 0.25             # share of the large graph's budget between two re-choices of candidates


class ConfigMetric:
    """The search metric of a large graph: every node at one fixed configuration (a
    *realisation*: a candidate with its turn counts, free family slid, "may stay" joints at the
    values they hold), and the exact transition time between them, raised to the floor except
    from home (index ``n``). A path's length in this metric is what that realisation costs in
    that order, so the search optimises the real scan time; the exact assignment
    (:func:`assign`) then picks the best candidates for the order found, and the search goes on
    from the new realisation."""

    def __init__(self, g: Graph, configs: np.ndarray):
        self.g = g
        self.n = len(configs)
        self.P = np.vstack([configs, g.home[None, :]])

    def __call__(self, a, b) -> np.ndarray:
        a, b = np.asarray(a, int), np.asarray(b, int)
        c = self.g.motion.cost(self.P[a], self.P[b])
        home = (a == self.n) | (b == self.n)
        return np.where(a == b, 0.0, np.where(home, c, np.maximum(c, self.g.floor_s)))

    def neighbours(self, k: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Each node's ``k`` nearest other nodes (a KD-tree on the configurations in seconds at
        cruise speed, ``2k`` candidates costed exactly) and home's ``k`` nearest (row ``n``)."""
        from scipy.spatial import cKDTree

        n, m = self.n, self.g.motion
        X = (self.P[:n] - m.lo) / m.v
        kq = min(n, 2 * k + 1)
        _, pre = cKDTree(X).query(X, k=kq, p=np.inf)
        pre = pre.reshape(n, kq)
        a = np.repeat(np.arange(n), kq)
        d = self(a, pre.reshape(-1)).reshape(n, kq)
        d = np.where(pre == np.arange(n)[:, None], np.inf, d)
        o = np.argsort(d, axis=1, kind="stable")[:, :min(k, n - 1)]
        nb = np.take_along_axis(pre, o, axis=1)
        nbd = np.take_along_axis(d, o, axis=1)
        hd = self(np.full(n, n), np.arange(n))
        ho = np.argsort(hd, kind="stable")[:k]
        return list(nb) + [ho], list(nbd) + [hd[ho]]


def _greedy_order(metric: ConfigMetric, nb: list, nbd: list) -> np.ndarray:
    """Greedy edge matching on the neighbour edges (cheapest first, no node with a third edge,
    no cycle), the fragments then joined from home, each to the nearest free fragment end."""
    n = metric.n
    a = np.repeat(np.arange(n), [len(x) for x in nb[:n]])
    b = np.concatenate(nb[:n]).astype(int)
    w = np.concatenate(nbd[:n])
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    o = np.lexsort((hi, lo, w))
    parent = list(range(n))
    deg = [0] * n
    adj: list[list[int]] = [[] for _ in range(n)]

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for u, v in zip(lo[o].tolist(), hi[o].tolist()):
        if deg[u] >= 2 or deg[v] >= 2:
            continue
        ru, rv = find(u), find(v)
        if ru == rv:
            continue
        parent[ru] = rv
        deg[u] += 1
        deg[v] += 1
        adj[u].append(v)
        adj[v].append(u)
    # fragments (paths): from each end, walk to the other end
    seen = np.zeros(n, bool)
    frags: list[list[int]] = []
    for s in range(n):
        if seen[s] or deg[s] == 2:
            continue
        frag, prev, x = [s], -1, s
        seen[s] = True
        while True:
            nxt = [y for y in adj[x] if y != prev]
            if not nxt:
                break
            prev, x = x, nxt[0]
            seen[x] = True
            frag.append(x)
        frags.append(frag)
    heads = np.array([f[0] for f in frags])
    tails = np.array([f[-1] for f in frags])
    free = np.ones(len(frags), bool)
    out: list[int] = []
    cur = n
    for _ in range(len(frags)):
        idx = np.flatnonzero(free)
        dh = metric(np.full(len(idx), cur), heads[idx])
        dt = metric(np.full(len(idx), cur), tails[idx])
        kh, kt = int(np.argmin(dh)), int(np.argmin(dt))
        if dh[kh] <= dt[kt]:
            f = frags[idx[kh]]
        else:
            f, kh = frags[idx[kt]][::-1], kt
        free[idx[kh]] = False
        out.extend(f)
        cur = f[-1]
    return np.array(out, int)


def _assign_work(g: Graph) -> int:
    """What an exact assignment costs, in node evaluations of a large graph: ``n / 8`` plus one
    per thousand candidate pairs between neighbours."""
    K = np.fromiter((len(c) for c in g.cands), int, g.n)
    return max(1, g.n // 8 + int(np.dot(K[:-1], K[1:])) // 1000)


def large_limit(g: Graph, budget_s: float) -> int:
    """The work limit of a large graph's search: the budget in node evaluations, at least one
    exact assignment."""
    return max(int(max(budget_s, 0.0) * LARGE_WORK_PER_SECOND), _assign_work(g))


def _solve_large(g: Graph, budget_s: float, seed: int, initial, stats: dict, c0: float,
                 deadline_cpu: float | None = None) -> Tour:
    """The search on a large graph (more than ``DENSE_MAX`` nodes): local search in the exact
    metric of one realisation (:class:`ConfigMetric`), re-realised by the exact assignment every
    ``REALISE_EVERY`` of the budget; the work is counted in node evaluations
    (``LARGE_WORK_PER_SECOND`` per second of budget) and assignments (:func:`_assign_work`)."""
    n = g.n
    K = np.fromiter((len(c) for c in g.cands), int, n)
    dp_work = _assign_work(g)
    limit = large_limit(g, budget_s)
    deadline = time.process_time() + GUARD_FACTOR * max(budget_s, 0.5) + 1.0
    if deadline_cpu is not None:
        deadline = min(deadline, deadline_cpu)
    rng = np.random.default_rng(seed)
    work = [0]
    # a first realisation: each node at its candidate nearest home, "may stay" joints at home
    C = realise(g.home[None, :], np.concatenate(g.cands))
    owner = np.repeat(np.arange(n), K)
    o = np.lexsort((np.arange(len(C)), g.motion.cost(g.home[None, :], C), owner))
    configs = C[o[np.searchsorted(owner[o], np.arange(n))]]
    metric = ConfigMetric(g, configs)
    nb, nbd = metric.neighbours(K_NEIGHBOURS)
    order = _greedy_order(metric, nb, nbd)
    stats["setup_cpu_s"] = round(time.process_time() - c0, 4)
    if initial is not None and len(initial) == n:       # a given order, if it is shorter here
        if _Path(metric, n, np.asarray(initial, int)).length() < _Path(metric, n, order).length():
            order = np.asarray(initial, int)
    best_order, best_cost, best_cfg, rounds = order, np.inf, configs[order], 0
    queue = deque([n] + order.tolist())           # nodes to look at, carried across realisations
    inq = np.ones(n + 1, bool)
    last = limit - dp_work                        # the final assignment fits in the budget
    # the exact assignment ending a round must fit before the deadline too: its CPU time (linear
    # in the nodes) is measured on the first twentieth of the order until a whole one has been
    # timed (half the setup's time, the guess before, was short on a loaded machine: a Bonn night
    # on the Yale03-like chain ended 0.3-0.5 s past budget + slack)
    a0 = time.process_time()
    head = max(1, min(n, max(10, n // 20)))
    assign(g, order[:head].tolist())
    assign_s = max(0.1, 0.5 * (time.process_time() - c0), (time.process_time() - a0) * n / head)
    while True:
        rounds += 1
        if rounds > 1:
            metric = ConfigMetric(g, configs)
            nb, nbd = metric.neighbours(K_NEIGHBOURS)
        path = _Path(metric, n, order)
        stop_at = min(last, work[0] + max(1, int(REALISE_EVERY * limit)))
        search_deadline = deadline - 1.2 * assign_s
        _local_search(path, nb, nbd, queue, inq, work, stop_at, search_deadline)
        _iterate(path, nb, nbd, rng, work, stop_at, search_deadline, stats, path.length)
        order = path.order()
        work[0] += dp_work
        a0 = time.process_time()
        _, cfg = assign(g, order.tolist())
        assign_s = time.process_time() - a0
        c = path_cost(g, cfg)
        if c < best_cost - 1e-9:
            best_order, best_cost, best_cfg = order, c, cfg
        if time.process_time() + 1.2 * assign_s > deadline and "wall clock" not in work:
            work.append("wall clock")
        if work[0] >= last or "wall clock" in work:
            stats["stopped_by"] = "budget"
            break
        new_configs = cfg[np.argsort(order)]
        # nodes the assignment moved, and their neighbours on the path, are looked at again
        moved = np.flatnonzero(np.any(np.abs(new_configs - configs) > 1e-9, axis=1))
        pos = np.empty(n, int)
        pos[order] = np.arange(n)
        around = np.clip(np.concatenate([pos[moved] - 1, pos[moved], pos[moved] + 1]), 0, n - 1)
        for u in order[np.unique(around)].tolist():
            if not inq[u]:
                inq[u] = True
                queue.append(u)
        configs = new_configs
    stats["realisations"] = rounds
    return Tour(best_order.tolist(), best_cfg, best_cost, stats), work


def solve(g: Graph, budget_s: float, seed: int = 0, initial: list[int] | None = None,
          deadline_cpu: float | None = None) -> Tour:
    """Order the nodes of ``g`` and choose their candidates (see the module docstring).
    ``deadline_cpu``: a ``time.process_time()`` by which the search stops whatever work is left
    (the planner's whole budget, :func:`btfrig.acquisition.planner.plan_scan`)."""
    t0 = time.perf_counter()
    c0 = time.process_time()
    n = g.n
    stats = {"nodes": n, "work": 0, "kicks": 0, "accepted": 0, "stopped_by": "converged"}
    if n == 0:
        return Tour([], np.zeros((0, len(g.home))), 0.0, stats)
    if n > DENSE_MAX:
        best, work = _solve_large(g, budget_s, seed, initial, stats, c0, deadline_cpu)
        return _finish(best, stats, work, large_limit(g, budget_s), t0, c0)
    limit = int(max(budget_s, 0.0) * WORK_PER_SECOND) + 4 * n
    # the guard counts this process's CPU time, not the wall clock: a loaded machine slows both
    # the work and the clock alike only for CPU time
    deadline = time.process_time() + GUARD_FACTOR * max(budget_s, 0.5) + 1.0
    if deadline_cpu is not None:
        deadline = min(deadline, deadline_cpu)
    rng = np.random.default_rng(seed)
    metric = NodeMetric(g)
    nb, nbd = metric.neighbours(K_NEIGHBOURS)
    stats["setup_cpu_s"] = round(time.process_time() - c0, 4)
    order = _nn_path(metric, n, nb)
    if initial is not None and _Path(metric, n, np.asarray(initial, int)).length() < _Path(metric, n, order).length():
        order = np.asarray(initial, int)
    path = _Path(metric, n, order)
    work = [0]
    if n > 1:
        queue = deque(path.t.tolist())
        inq = np.ones(n + 1, bool)
        _local_search(path, nb, nbd, queue, inq, work, limit, deadline)
    exact = n <= EXACT_ILS_MAX
    dp_work = max(1, n // 8)

    def exact_cost(o) -> float:
        work[0] += dp_work
        return path_cost(g, assign(g, o.tolist())[1])

    judge = (lambda: exact_cost(path.order())) if exact else path.length
    _iterate(path, nb, nbd, rng, work, limit, deadline, stats, judge)
    order = path.order().tolist()
    if n <= EXACT_POLISH_MAX:
        order = _polish(g, order, work, max(limit, work[0] + 4 * n * n))   # at least a full pass
    _, configs = assign(g, order)
    return _finish(Tour(order, configs, path_cost(g, configs), stats), stats, work, limit, t0, c0)


def _finish(best: Tour, stats: dict, work: list, limit: int, t0: float, c0: float) -> Tour:
    stats["work"] = int(work[0])
    stats["work_limit"] = limit
    if "wall clock" in work:
        stats["stopped_by"] = "wall clock"
    elif work[0] >= limit:
        stats["stopped_by"] = "budget"
    stats["seconds"] = round(time.perf_counter() - t0, 4)
    stats["cpu_s"] = round(time.process_time() - c0, 4)
    return best


# ---------------------------------------------------------------------------- lower bounds
def _bound_points(g: Graph) -> tuple[np.ndarray, np.ndarray]:
    """Candidate points for the bounds: periodic joints reduced mod 360 (every turn count is the
    same point), free families with their moving joints relaxed (NaN: costs nothing); duplicates
    dropped. Returns (points (M, J), node of each point), grouped by node."""
    m = g.motion
    J = len(g.home)
    if g.n == 0:
        return np.zeros((0, J)), np.zeros(0, int)
    lens = np.fromiter((len(c) for c in g.cands), int, g.n)
    C, F = np.concatenate(g.cands), np.concatenate(g.coefs)
    owner = np.repeat(np.arange(g.n), lens)
    X = np.where(F != 0, np.nan, C)
    X = np.where(m.periodic, np.mod(X, 360.0), X)
    key = np.round(np.nan_to_num(X, nan=1e9), 6)
    _, first = np.unique(np.column_stack([owner, key]), axis=0, return_index=True)
    first = np.sort(first)
    return X[first], owner[first]


def _min_in(g: Graph, pts: np.ndarray, owner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per node, the least edge cost into it from another node and from home (dense: small
    graphs; :func:`_sparse_edges` for large ones)."""
    m = g.motion
    n = g.n
    best = np.full(n, np.inf)
    from_home = np.full(n, np.inf)
    np.minimum.at(from_home, owner, m.lower_cost(g.home[None, :], pts))   # home -> node: no floor
    if n == 1:
        return best, from_home
    D = np.maximum(m.lower_cost(pts[:, None, :], pts[None, :, :]), g.floor_s)
    D[owner[:, None] == owner[None, :]] = np.inf
    np.minimum.at(best, owner, D.min(axis=0))
    return best, from_home


def _held_karp(g: Graph, pts: np.ndarray, owner: np.ndarray, iterations: int) -> float:
    """1-tree bound with node penalties for the path home -> all nodes (free end).

    A dummy end node E joined to every node at cost 0 turns the path into a cycle through home and
    E; the 1-tree is a minimum spanning tree on the nodes and home plus E's two edges (one of them
    to home, the other the cheapest penalised one). Penalties follow the subgradient (degree - 2).
    """
    m = g.motion
    n = g.n
    N = n + 1                                   # nodes + home (index n)
    D = np.full((N, N), np.inf)
    pc = np.maximum(m.lower_cost(pts[:, None, :], pts[None, :, :]), g.floor_s)
    # node-to-node: min over their points
    tmp = np.full((n, len(pts)), np.inf)
    np.minimum.at(tmp, owner, pc)
    tmp2 = np.full((n, n), np.inf)
    np.minimum.at(tmp2.T, owner, tmp.T)
    D[:n, :n] = tmp2
    hc = np.full(n, np.inf)
    np.minimum.at(hc, owner, m.lower_cost(g.home[None, :], pts))
    D[n, :n] = D[:n, n] = hc
    np.fill_diagonal(D, np.inf)
    pi = np.zeros(N)
    best = -np.inf
    # initial step from a feasible path length (the nearest-neighbour path on D)
    ub = _nn_length(D, n)
    lam = 2.0
    stall = 0
    for it in range(iterations):
        W = D + pi[:, None] + pi[None, :]
        tree_w, deg = _mst(W)
        # E: one edge to home, one to the cheapest other node
        e_other = int(np.argmin(pi[:n]))
        val = tree_w + (pi[n] + 0.0) + pi[e_other] - 2.0 * pi.sum()
        deg = deg.copy()
        deg[n] += 1
        deg[e_other] += 1
        if val > best + 1e-9:
            best, stall = val, 0
        else:
            stall += 1
            if stall >= 5:
                lam *= 0.5
                stall = 0
        sub = deg - 2.0
        norm = float(np.dot(sub, sub))
        if norm == 0.0:
            break                               # the 1-tree is a path: the bound is tight
        step = lam * max(ub - val, 1e-6) / norm
        pi = pi + step * sub
        if lam < 1e-4:
            break
    return float(best)


def _nn_length(D: np.ndarray, home: int) -> float:
    n = len(D) - 1
    left = np.ones(len(D), bool)
    left[home] = False
    cur, tot = home, 0.0
    for _ in range(n):
        c = np.where(left, D[cur], np.inf)
        nxt = int(np.argmin(c))
        tot += float(c[nxt])
        left[nxt] = False
        cur = nxt
    return tot


def _mst(W: np.ndarray) -> tuple[float, np.ndarray]:
    """Prim's algorithm on a dense symmetric matrix: (weight, degree of every vertex)."""
    N = len(W)
    inside = np.zeros(N, bool)
    inside[0] = True
    best = W[0].copy()
    parent = np.zeros(N, int)
    deg = np.zeros(N)
    tot = 0.0
    best[0] = np.inf
    for _ in range(N - 1):
        v = int(np.argmin(np.where(inside, np.inf, best)))
        tot += float(best[v])
        deg[v] += 1
        deg[parent[v]] += 1
        inside[v] = True
        upd = (~inside) & (W[v] < best)
        best[upd] = W[v][upd]
        parent[upd] = v
    return tot, deg


TREE_K = 12                   # nearest points per point costed exactly by the tree bound


def _sparse_edges(g: Graph, pts: np.ndarray, owner: np.ndarray, k: int = TREE_K):
    """Lower weights of the node graph without the dense matrix (for :func:`_tree_weight` and the
    entering and leaving bounds).

    Every point is costed exactly against its ``k`` nearest points in the coordinates of
    :func:`_scaled` (a KD-tree, L-infinity). A point ``q`` farther than the ``k``-th, at distance
    ``rho``, differs in some joint ``j`` by at least ``rho v_j``, so the transition costs at least
    ``r = min_j (T_j(rho v_j) + s_j)`` (and the floor). With ``R_u`` the least ``r`` of node
    ``u``'s points, a listed node pair costs at least ``min(its least costed pair,
    max(R_u, R_v))`` and a pair not listed at least ``max(R_u, R_v)``. Points with an "any
    value" joint are not in the KD-tree; they are costed against every point (pairs no cheaper
    than ``max(R_u, R_v)`` dropped). ``pts`` are grouped by node (``owner`` ascending, every
    node present), as :func:`bound_graph` returns them. Returns (u, v, w) with u < v, one row
    per listed pair, ``R`` (n,) and ``home`` (n,) the exact lower cost from home to every node.
    """
    m = g.motion
    n = g.n
    nanrow = np.any(np.isnan(pts), axis=1)
    fin = np.flatnonzero(~nanrow)
    R = np.full(n, np.inf)
    a = b = np.zeros(0, int)
    if len(fin) > 1:
        from scipy.spatial import cKDTree

        X, box = _scaled(g, pts[fin])
        kq = min(len(fin), k + 1)
        dk, pre = cKDTree(X, boxsize=box).query(X, k=kq, p=np.inf)
        pre = pre.reshape(len(fin), kq)
        if kq < len(fin):
            rho = dk.reshape(len(fin), kq)[:, -1]
            T, S = m.joint_times(rho[:, None] * m.v[None, :])
            np.minimum.at(R, owner[fin], np.maximum((T + S).min(axis=1), g.floor_s))
        a, b = np.repeat(fin, kq), fin[pre.reshape(-1)]
        keep = owner[a] != owner[b]
        a, b = a[keep], b[keep]
    us, vs = [owner[a]], [owner[b]]
    ws = [np.maximum(m.lower_cost(pts[a], pts[b]), g.floor_s)]
    nanp = np.flatnonzero(nanrow)
    starts = np.searchsorted(owner, np.arange(n))             # points are grouped by node
    for s0 in range(0, len(nanp), 16):          # "any value" points: against every point
        P = nanp[s0:s0 + 16]
        c = np.maximum(m.lower_cost(pts[P][:, None, :], pts[None, :, :]), g.floor_s)
        cn = np.minimum.reduceat(c, starts, axis=1)
        cn[np.arange(len(P)), owner[P]] = np.inf
        ii, v = np.nonzero(cn < np.maximum(R[owner[P]][:, None], R[None, :]))
        us.append(owner[P][ii])
        vs.append(v)
        ws.append(cn[ii, v])
    u, v, w = np.concatenate(us), np.concatenate(vs), np.concatenate(ws)
    w = np.minimum(w, np.maximum(R[u], R[v]))
    lo, hi = np.minimum(u, v), np.maximum(u, v)
    key = lo * max(n, 1) + hi
    o = np.lexsort((w, key))
    key, w = key[o], w[o]
    first = np.r_[True, key[1:] != key[:-1]] if len(key) else np.zeros(0, bool)
    key, w = key[first], w[first]
    home = np.full(n, np.inf)
    np.minimum.at(home, owner, m.lower_cost(g.home[None, :], pts))
    return key // max(n, 1), key % max(n, 1), w, R, home


def _tree_weight(n: int, u, v, w, R, home) -> float:
    """Weight of a minimum spanning tree over home and the nodes for the lower weights of
    :func:`_sparse_edges` (a path from home through every node is a spanning tree, so no path is
    shorter; lower weights can only lower the tree). The pairs not listed (weight
    ``max(R_u, R_v)``) are replaced by a star from the node of least ``R``: each of them is the
    largest edge on a cycle through the star's centre, so the tree's weight is unchanged."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import minimum_spanning_tree

    N = n + 1                                   # home is vertex n
    c0 = int(np.argmin(R))
    us, vs, ws = [u, np.full(n, n)], [v, np.arange(n)], [w, home]
    if np.isfinite(R[c0]):
        others = np.flatnonzero((np.arange(n) != c0) & np.isfinite(R))
        us.append(np.full(len(others), c0))
        vs.append(others)
        ws.append(R[others])
    u, v, w = np.concatenate(us), np.concatenate(vs), np.concatenate(ws)
    lo, hi = np.minimum(u, v), np.maximum(u, v)
    key = lo * N + hi
    o = np.lexsort((w, key))
    key, w = key[o], w[o]
    first = np.r_[True, key[1:] != key[:-1]]
    key, w = key[first], w[first]
    # csgraph reads a zero weight as "no edge": every weight is shifted by one (every spanning
    # tree has N - 1 edges, so the shift moves every tree's weight alike)
    A = coo_matrix((w + 1.0, (key // N, key % N)), shape=(N, N)).tocsr()
    tree = minimum_spanning_tree(A)
    if tree.nnz != N - 1:
        raise AssertionError(f"planner: the tree bound spans {tree.nnz + 1} of {N} vertices")
    return float(tree.sum() - (N - 1))


def bound_graph(g: Graph) -> tuple[Graph, np.ndarray, np.ndarray]:
    """The graph the bounds are taken on: ``g`` without its hubs (see :func:`lower_bounds`), with
    the relaxed points of its nodes (:func:`_bound_points`)."""
    pts, owner = _bound_points(g)
    hub = np.ones(g.n, bool)                     # every point of the node has an "any value" joint
    np.logical_and.at(hub, owner, np.any(np.isnan(pts), axis=1))
    keep_nodes = np.flatnonzero(~hub)
    remap = np.full(g.n, -1)
    remap[keep_nodes] = np.arange(len(keep_nodes))
    sel = ~hub[owner]
    h = Graph(g.motion, g.home, [g.cands[u] for u in keep_nodes], [g.coefs[u] for u in keep_nodes], g.floor_s)
    return h, pts[sel], remap[owner[sel]]


def lower_bounds(g: Graph, hk_iterations: int = HK_ITERATIONS) -> dict[str, float]:
    """Lower bounds of the path cost over every order and every candidate (see module docstring).

    A *hub* is a node some of whose joints may take any value (a free family relaxed, an arc at a
    light pole): in the relaxed metric it would sit at no distance from many nodes. A path
    u -> hub -> v costs at least the direct u -> v (the motion model is a metric: the trapezoid
    time is subadditive), so the bounds are taken over the other nodes with hubs skipped, which
    is still a bound of the whole path.
    """
    h, pts, owner = bound_graph(g)
    n = h.n
    if n == 0:
        return {"entering": 0.0, "leaving": 0.0}
    dense = n <= DENSE_MAX and len(pts) <= 4 * DENSE_MAX
    if dense:
        from_nodes, from_home = _min_in(h, pts, owner)
    else:
        u, v, w, R, from_home = _sparse_edges(h, pts, owner)
        from_nodes = R.copy()
        np.minimum.at(from_nodes, u, w)
        np.minimum.at(from_nodes, v, w)
    out = {"entering": float(np.minimum(from_nodes, from_home).sum())}
    # the cost is symmetric: a node's cheapest way out to another node is its cheapest way in from
    # one; home leaves once, every node but the last leaves once (the path does not return)
    if n > 1:
        out["leaving"] = float(from_home.min()) + float(from_nodes.sum() - from_nodes.max())
    else:
        out["leaving"] = float(from_home.min())
    if n > 1 and dense:
        out["held_karp"] = _held_karp(h, pts, owner, hk_iterations)
    elif n > 1:
        out["tree"] = _tree_weight(n, u, v, w, R, from_home)
    return out
