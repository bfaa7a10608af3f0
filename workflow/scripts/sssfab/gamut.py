"""The gamut of a machine: every homogeneous layer layout and its BSSRDF (paper Sec. 4.1).

All layouts share the machine's volume thickness N (in z steps), at most N_l
layers, each at least the minimal thickness, adjacent layers of different
materials. Their profiles live in the frequency domain, where layers are added
(Eq. 6): a profile is the spectrum R^(k) [n_k, 3] on a geometric k grid,
embedded as the vector R^(k_j) sqrt(k_j^2 dlnk / 2 pi), so that by Parseval
(int |R|^2 2 pi r dr = 1/(2 pi) int |R^|^2 k dk) squared Euclidean distances
are the paper's Eq. 3 and ratios of them Eq. 5.

Construction, bottom to top (Sec. 4.1):

* M^1: slabs of each material from the minimal thickness to N in single steps,
  clustered by k-means (:func:`cluster_by_tolerance`) until every member lies
  within ``cluster_tolerance`` (relative L2) of its cluster's mean; a cluster
  is then cut into runs of consecutive thickness, so that it stands for one
  material and an interval of thicknesses;
* M^{i+1}: every pair (M^1 cluster on top, M^i cluster below) with different
  materials at the junction and room left is a *group*; its reflectance is
  Eq. 6 applied to the two representatives (cluster means), once per group
  rather than once per layout. Groups are clustered again, per top material,
  on their two reflectances as seen through an index-matched top, of the
  unscattered beam and of diffuse light (what the next layer on top needs);
* the final set: the groups (and single slabs) that contain a layout of
  thickness exactly N, with the reflectance seen through the air-facing top,
  clustered once more. Each final group is realised by one concrete layout
  (a witness) whose exact spectrum is stored.

Query (:meth:`Gamut.query`): the nearest final clusters by their
representatives; among their members, by exact spectra, the best layout of
each of the few best material sequences; then a pattern search that moves
single layer boundaries while the exact error drops (all constraints kept).
Neighbouring targets try the same layouts: each layout's spectrum is computed
once per query.
"""

from __future__ import annotations

import heapq
import json
import logging
from dataclasses import asdict, dataclass, field

import numpy as np
from sklearn.cluster import KMeans

from . import config, io, optics, transport
from .bssrdf import RadialProfile, channel_errors, relative_error
from .logs import Progress
from .material import Material
from .volume import Hardware, LayeredVolume, Layout, check_layout

log = logging.getLogger(__name__)

ERROR_CHUNK = 8192  # (target, candidate) pairs compared together by the refinement (~12 MB of spectra)
DISTANCE_CHUNK = 2**22  # (target, layout) distances held at once by the query's starts (32 MB)
SPECTRA_CHUNK = 4096  # layouts whose spectra are computed together (~40 MB of slab terms)


@dataclass(frozen=True)
class GamutMapSettings:
    """The config's ``gamut.map`` section: the grid of grey materials the map is drawn over (mm^-1)."""

    sigma_s_prime: tuple[float, float]
    sigma_a: tuple[float, float]
    n: int
    log_spacing: bool
    max_relative_error: float

    def __post_init__(self):
        for axis in ("sigma_s_prime", "sigma_a"):
            object.__setattr__(self, axis, tuple(float(v) for v in getattr(self, axis)))
        problems = [f"gamut.map.{axis}: the range [{low}, {high}] must have min < max"
                    for axis, (low, high) in (("sigma_s_prime", self.sigma_s_prime), ("sigma_a", self.sigma_a))
                    if low >= high]
        if problems:
            raise config.ConfigError(problems)


@dataclass(frozen=True)
class GamutSettings:
    """The config's ``gamut`` section: the clustering of the layouts (Sec. 4.1) and the map (Figure 4)."""

    cluster_tolerance: float
    max_clusters: int
    n_k: int
    map: GamutMapSettings

    @classmethod
    def from_config(cls, section: dict) -> "GamutSettings":
        values = config.with_defaults("gamut", section)
        return cls(**dict(values, map=GamutMapSettings(**values["map"])))

    def to_config(self) -> dict:
        return dict(asdict(self), map=dict(asdict(self.map), sigma_s_prime=list(self.map.sigma_s_prime),
                                           sigma_a=list(self.map.sigma_a)))


@dataclass(frozen=True)
class HomogeneousSettings:
    """The config's ``homogeneous`` section: how the query searches the gamut (:meth:`Gamut.query`), and the error
    beyond which a target (or a pixel) is reported as outside the gamut."""

    n_probe: int
    n_starts: int
    warn_relative_error: float

    @classmethod
    def from_config(cls, section: dict) -> "HomogeneousSettings":
        return cls(**config.with_defaults("homogeneous", section))


@dataclass(frozen=True)
class SpectralSpace:
    """Geometric k grid (rad/mm) and the Parseval weights sqrt(k^2 dlnk / 2 pi) (mm^-1)."""

    k: np.ndarray
    weights: np.ndarray

    @classmethod
    def create(cls, k_min: float, k_max: float, n_k: int) -> "SpectralSpace":
        k = np.geomspace(k_min, k_max, n_k)
        dln = np.log(k_max / k_min) / (n_k - 1)
        ends = np.ones(n_k)
        ends[[0, -1]] = 0.5
        return cls(k=k, weights=np.sqrt(k**2 * dln * ends / (2.0 * np.pi)))

    @classmethod
    def for_materials(cls, materials, hardware: Hardware, n_k: int) -> "SpectralSpace":
        """A grid resolving the slowest (absorption) and fastest (shallowest source) scales."""
        sigma_t = np.array([m.sigma_t_prime for m in materials])
        sigma_tr = np.array([m.sigma_tr for m in materials])
        shallowest = min(1.0 / sigma_t.max(), 0.5 * hardware.min_steps * hardware.z_step_mm)
        k_min = 0.05 * min(sigma_tr.min(), 1.0 / hardware.volume_mm[2], 1.0)
        return cls.create(k_min, 25.0 / shallowest, n_k)

    def embed(self, spectrum: np.ndarray) -> np.ndarray:
        """[..., n_k, 3] spectra to [..., 3 n_k] vectors whose squared distances are Eq. 3."""
        weighted = spectrum * self.weights[:, None]
        return weighted.reshape(weighted.shape[:-2] + (-1,))


def material_sequences(layouts: np.ndarray, n_materials: int) -> np.ndarray:
    """One integer per layout [..., N_l, 2] that is the same exactly when their materials, top to bottom, are."""
    return np.sum((layouts[..., 0] + 1) * (n_materials + 1) ** np.arange(layouts.shape[-2]), axis=-1)


def relative_errors(target: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """Eq. 5 between embedded target(s) [..., D] and candidates [..., D] (broadcast)."""
    return np.sum((candidates - target) ** 2, axis=-1) / np.sum(target**2, axis=-1)


def _squared_distances(targets: np.ndarray, candidates: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Squared distances [n_t, n_c] between vectors [n_t, D] and [n_c, D] near ``centre`` [D], by matrix products.

    |t - c|^2 = |t'|^2 - 2 t'.c' + |c'|^2 with t' = t - centre, c' = c - centre: the round-off is
    relative to the spread about the centre, not to the vectors' own length.
    """
    targets, candidates = targets - centre, candidates - centre
    out = targets @ candidates.T
    out *= -2.0
    out += np.sum(targets**2, axis=1)[:, None]
    out += np.sum(candidates**2, axis=1)[None, :]
    return out


def cluster_by_tolerance(
    vectors: np.ndarray, tolerance: float, seed: int, max_clusters: int | None = None, branching: int = 8
) -> np.ndarray:
    """k-means clusters whose members all lie within ``tolerance`` (relative L2) of their mean.

    The widest cluster (largest member distance from its mean, relative to the
    mean's norm) is split by k-means (scikit-learn) into up to ``branching``
    parts, again and again, until every cluster meets the tolerance or there
    are ``max_clusters`` of them. Returns labels [n] (0 .. n_clusters-1).
    """
    def entry(members):
        points = vectors[members]
        centre = points.mean(axis=0)
        spread = np.sqrt(np.max(np.sum((points - centre) ** 2, axis=1)))
        return (-spread / max(np.linalg.norm(centre), 1e-300), len(heap_ids), members)

    heap_ids: list = []
    heap = [entry(np.arange(len(vectors)))]
    heap_ids.append(0)
    done = []
    while heap:
        relative_spread, _, members = heapq.heappop(heap)
        full = max_clusters is not None and len(heap) + len(done) + branching > max_clusters
        if len(members) == 1 or -relative_spread <= tolerance or full:
            done.append(members)
            continue
        split = KMeans(n_clusters=min(branching, len(members)), n_init=1, random_state=seed).fit_predict(vectors[members])
        parts = np.unique(split)
        if parts.size == 1:  # identical points under floating-point noise
            done.append(members)
            continue
        for part in parts:
            heapq.heappush(heap, entry(members[split == part]))
            heap_ids.append(0)
    labels = np.empty(len(vectors), dtype=np.int64)
    for label, members in enumerate(sorted(done, key=lambda m: m[0])):
        labels[members] = label
    return labels


@dataclass
class _Slabs:
    """Adding terms of every single slab (:func:`sssfab.optics.adding_terms`), [material, steps, term, n_k, 3]."""

    air: np.ndarray  # top layer: air above, index-matched below; the four terms an air face needs
    buried: np.ndarray  # inner layer: index-matched on both sides

    @classmethod
    def compute(cls, materials, hardware: Hardware, space: SpectralSpace, eta: float) -> "_Slabs":
        """Every material from 1 to N steps (index 0, a zero-thickness slab, is never used and left zero).

        The k = 0 totals come from radiative transfer, one series per material
        (:func:`sssfab.transport.slab_totals_series`), the shapes from diffusion.
        """
        sigma_a = np.array([m.sigma_a for m in materials])
        sigma_s = np.array([m.sigma_s_prime for m in materials])
        n, dz = hardware.total_steps, hardware.z_step_mm
        air_totals, buried_totals = transport.slab_totals_series(sigma_a, sigma_s, dz, n, eta)
        shape = (len(materials), n, 3)
        sa, ss = np.broadcast_to(sigma_a[:, None], shape), np.broadcast_to(sigma_s[:, None], shape)
        th = np.broadcast_to(np.arange(1, n + 1) * dz, shape[:2])
        air = optics.adding_terms(optics.slab_spectra(sa, ss, th, space.k, optics.boundary_coefficient(eta), air_totals))
        buried = optics.adding_terms(optics.slab_spectra(sa, ss, th, space.k, 1.0, buried_totals))
        pad = ((0, 0), (1, 0)) + ((0, 0),) * 3
        return cls(air=np.pad(air[:, :, :4], pad), buried=np.pad(buried, pad))


def _dilate(sets: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """Thickness sets [..., N+1] of a base after putting a layer of lo..hi steps on top."""
    n = sets.shape[-1]
    cumulative = np.concatenate([np.zeros(sets.shape[:-1] + (1,), dtype=np.int64), np.cumsum(sets, axis=-1)], -1)
    t = np.arange(n)
    upper = np.clip(t - lo + 1, 0, n)
    lower = np.clip(t - hi, 0, n)
    return (cumulative[..., upper] - cumulative[..., lower]) > 0


@dataclass
class _Level:
    """Clusters of layouts with a given number of layers (level 1: single slabs).

    Level 1 clusters are (material, lo..hi steps); higher levels are made of
    groups (top: level-1 cluster, base: cluster of the level below).
    """

    top_material: np.ndarray  # [C]
    sets: np.ndarray  # [C, N+1] bool: thicknesses (steps) that members have
    buried: np.ndarray  # [C, 2, n_k, 3] representative reflectances (beam, diffuse) through an index-matched top
    group_top: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    group_base: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    group_cluster: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    lo: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # level 1 only
    hi: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # level 1 only
    # While the final set is realised: thickness sets [G, N+1] of the groups, and each cluster's groups.
    group_sets: np.ndarray | None = None
    cluster_groups: list | None = None


class Gamut:
    """The precomputed gamut of one machine and material set (see module docstring)."""

    def __init__(self, materials, hardware: Hardware, settings: GamutSettings, seed: int, eta: float):
        self.materials = list(materials)
        self.hardware = hardware
        self.settings = dict(settings.to_config(), seed=int(seed))  # as built, kept in the gamut's file
        self.eta = eta
        self.space = SpectralSpace.for_materials(self.materials, hardware, settings.n_k)
        self.slabs = _Slabs.compute(self.materials, hardware, self.space, eta)
        self.levels: list[_Level] = []
        self.final_layouts = np.zeros((0, hardware.n_layers, 2), dtype=np.int32)
        self.final_exact = np.zeros((0, 3 * len(self.space.k)))
        self.final_labels = np.zeros(0, dtype=np.int64)
        self.final_centres = np.zeros((0, 3 * len(self.space.k)))
        self.counts: dict[str, int] = {}

    # ----------------------------------------------------------------- exact spectra
    def layout_spectra(self, layouts: np.ndarray) -> np.ndarray:
        """Exact reflectance spectra [n, n_k, 3] of layouts [n, N_l, 2] (material, steps); material -1 pads.

        Layers are added bottom up over the black backing (:func:`sssfab.optics.add_layer`); layer 0
        faces the air, the others are inner layers.
        """
        layouts = np.asarray(layouts)
        below = None
        for layer in range(layouts.shape[1] - 1, -1, -1):
            mat, steps = layouts[:, layer, 0], layouts[:, layer, 1]
            present = mat >= 0
            if not present.any():
                continue
            m, s = np.where(present, mat, 0), np.where(present, steps, 1)
            slabs = self.slabs.air if layer == 0 else self.slabs.buried
            new = optics.add_layer(slabs[m, s], below, air_facing=layer == 0)
            if not present.all():
                keep = present.reshape((-1,) + (1,) * (new.ndim - 1))
                new = np.where(keep, new, 0.0 if below is None else below)
            below = new
        return below

    def embed_layouts(self, layouts: np.ndarray) -> np.ndarray:
        return self.space.embed(self.layout_spectra(layouts))

    # ----------------------------------------------------------------- construction
    def build(self) -> "Gamut":
        hw, seed, tol = self.hardware, int(self.settings["seed"]), float(self.settings["cluster_tolerance"])
        self._cap = int(self.settings["max_clusters"])
        n, n_min = hw.total_steps, hw.min_steps
        self.counts = {"slab_spectra": len(self.materials) * (n - n_min + 1), "group_spectra": 0}
        progress = Progress("gamut: layouts", hw.n_layers + 1, "steps (layers, then the final set)")
        self.levels = [self._first_level(tol, seed)]
        log.info("M^1: %d slabs in %d clusters", self.counts["slab_spectra"], len(self.levels[0].top_material))
        progress.advance()
        finals = [("slab", mat) for mat in range(len(self.materials))]
        for level_index in range(1, hw.n_layers):
            groups, reaches_n = self._next_level(self.levels[-1], tol, seed)
            progress.advance()
            if groups is None:
                break
            self.levels.append(groups)
            groups_final = np.flatnonzero(reaches_n)
            finals.extend(("group", level_index, g) for g in groups_final)
            log.info(
                "M^%d: %d groups in %d clusters, %d groups reach the volume thickness",
                level_index + 1, len(groups.group_top), len(groups.top_material), len(groups_final),
            )
        self._finalise(finals, tol, seed)
        progress.finish()
        return self

    def _first_level(self, tol: float, seed: int) -> _Level:
        hw = self.hardware
        steps = np.arange(hw.min_steps, hw.total_steps + 1)
        mats, los, his = [], [], []
        for mat in range(len(self.materials)):
            vectors = self._base_vectors(optics.add_layer(self.slabs.buried[mat, steps]))
            labels = cluster_by_tolerance(vectors, tol, seed)
            # Cut clusters into runs of consecutive thickness: each cluster is then (material, lo..hi).
            run_start = np.flatnonzero(np.r_[True, labels[1:] != labels[:-1]])
            run_end = np.r_[run_start[1:], len(steps)] - 1
            mats.extend([mat] * len(run_start))
            los.extend(steps[run_start])
            his.extend(steps[run_end])
        lo, hi = np.array(los), np.array(his)
        sets = np.zeros((len(lo), hw.total_steps + 1), dtype=bool)
        for c, (a, b) in enumerate(zip(lo, hi)):
            sets[c, a : b + 1] = True
        level = _Level(top_material=np.array(mats), sets=sets, buried=np.zeros(0), lo=lo, hi=hi)
        self._buried_reps = self._mean_over_runs(self.slabs.buried, level)
        level.buried = optics.add_layer(self._buried_reps)
        return level

    def _base_vectors(self, bases: np.ndarray) -> np.ndarray:
        """Bases' reflectance pairs [n, 2, n_k, 3] as vectors [n, 6 n_k] whose squared distances are Eq. 3 summed."""
        return self.space.embed(bases).reshape(len(bases), -1)

    @staticmethod
    def _mean_over_runs(table, level: _Level) -> np.ndarray:
        return np.stack([table[m, a : b + 1].mean(axis=0) for m, a, b in zip(level.top_material, level.lo, level.hi)])

    def _next_level(self, base: _Level, tol: float, seed: int):
        """Groups (level-1 cluster on top of a ``base`` cluster) and their clusters."""
        hw, first = self.hardware, self.levels[0]
        n = hw.total_steps
        tops, bases, sets = [], [], []
        for a in range(len(first.lo)):
            lo, hi = first.lo[a], first.hi[a]
            candidates = np.flatnonzero(base.top_material != first.top_material[a])
            dilated = _dilate(base.sets[candidates], lo, hi)
            keep = dilated.any(axis=1)
            tops.append(np.full(keep.sum(), a))
            bases.append(candidates[keep])
            sets.append(dilated[keep])
        if not tops or sum(len(t) for t in tops) == 0:
            return None, None
        top, base_index = np.concatenate(tops), np.concatenate(bases)
        group_sets = np.concatenate(sets)
        buried = optics.add_layer(self._buried_reps[top], base.buried[base_index])
        self.counts["group_spectra"] += len(top)
        # Cluster per top material on the reflectance the next layer up will see.
        extendable = group_sets[:, : n - hw.min_steps + 1].any(axis=1)
        group_cluster = np.full(len(top), -1)
        top_material = first.top_material[top]
        offset = 0
        for mat in range(len(self.materials)):
            members = np.flatnonzero((top_material == mat) & extendable)
            if members.size == 0:
                continue
            share = max(1, int(self._cap * members.size / extendable.sum()))
            labels = cluster_by_tolerance(self._base_vectors(buried[members]), tol, seed, share)
            group_cluster[members] = labels + offset
            offset += labels.max() + 1
        clustered = group_cluster >= 0
        counts = np.bincount(group_cluster[clustered], minlength=offset)
        cluster_buried = np.zeros((offset,) + buried.shape[1:])
        np.add.at(cluster_buried, group_cluster[clustered], buried[clustered])
        cluster_buried /= np.maximum(counts, 1)[:, None, None, None]
        cluster_sets = np.zeros((offset, n + 1), dtype=bool)
        np.logical_or.at(cluster_sets, group_cluster[clustered], group_sets[clustered])
        cluster_top = np.zeros(offset, dtype=np.int64)
        cluster_top[group_cluster[clustered]] = top_material[clustered]
        order = np.argsort(group_cluster, kind="stable")
        bounds = np.searchsorted(group_cluster[order], np.arange(offset + 1))
        level = _Level(
            top_material=cluster_top, sets=cluster_sets, buried=cluster_buried,
            group_top=top, group_base=base_index, group_cluster=group_cluster, group_sets=group_sets,
            cluster_groups=[order[bounds[c] : bounds[c + 1]] for c in range(offset)],
        )
        return level, group_sets[:, n]

    # ----------------------------------------------------------------- witnesses and final set
    def _witness(self, level_index: int, cluster: int, steps: int, memo: dict):
        """One concrete layout (tuple top first) of ``cluster`` at ``level_index`` with ``steps`` total."""
        key = (level_index, cluster, steps)
        if key in memo:
            return memo[key]
        first = self.levels[0]
        result = None
        if level_index == 0:
            if first.lo[cluster] <= steps <= first.hi[cluster]:
                result = ((int(first.top_material[cluster]), int(steps)),)
        else:
            level = self.levels[level_index]
            groups = level.cluster_groups[cluster]
            for g in groups[level.group_sets[groups, steps]]:
                result = self._group_witness(level_index, int(g), steps, memo)
                if result is not None:
                    break
        memo[key] = result
        return result

    def _group_witness(self, level_index: int, group: int, steps: int, memo: dict):
        level, first = self.levels[level_index], self.levels[0]
        top, base = level.group_top[group], level.group_base[group]
        base_sets = self.levels[level_index - 1].sets[base]
        lo, hi = first.lo[top], first.hi[top]
        options = [t for t in range(lo, hi + 1) if 0 <= steps - t < len(base_sets) and base_sets[steps - t]]
        for t_top in sorted(options, key=lambda t: abs(t - 0.5 * (lo + hi))):
            rest = self._witness(level_index - 1, int(base), steps - t_top, memo)
            if rest is not None:
                return ((int(first.top_material[top]), int(t_top)),) + rest
        return None

    def _finalise(self, finals, tol: float, seed: int) -> None:
        hw = self.hardware
        memo: dict = {}
        layouts = []
        for item in finals:
            if item[0] == "slab":
                layouts.append(((item[1], hw.total_steps),))
            else:
                layout = self._group_witness(item[1], item[2], hw.total_steps, memo)
                if layout is None:  # the group's thickness set promised a layout: this cannot happen
                    raise RuntimeError(f"no layout realises final group {item}")
                layouts.append(layout)
        array = np.full((len(layouts), hw.n_layers, 2), -1, dtype=np.int32)
        for i, layout in enumerate(layouts):
            array[i, : len(layout)] = layout
        array[:, :, 1] = np.where(array[:, :, 0] < 0, 0, array[:, :, 1])
        self.final_layouts = array
        self.final_exact = self.embed_layouts(array)
        self.counts["final_spectra"] = len(array)
        self.final_labels = cluster_by_tolerance(self.final_exact, tol, seed, self._cap)
        n_clusters = self.final_labels.max() + 1
        centres = np.zeros((n_clusters, self.final_exact.shape[1]))
        np.add.at(centres, self.final_labels, self.final_exact)
        self.final_centres = centres / np.bincount(self.final_labels)[:, None]
        log.info("final set: %d layouts in %d clusters", len(array), n_clusters)
        for level in self.levels[1:]:
            level.group_sets = level.cluster_groups = None  # only needed while realising witnesses

    # ----------------------------------------------------------------- queries
    def query(self, targets: np.ndarray, n_probe: int = 4, n_starts: int = 3, refine: bool = True, channel=None,
              sequence: int | None = None):
        """Best layouts for embedded target spectra [n_q, D].

        Searches the ``n_probe`` final clusters nearest to each target, takes the
        best of their layouts by exact spectra for each of the ``n_starts`` best
        material sequences among them, and refines each
        (:meth:`refine`). With ``channel`` (0, 1, 2) only that channel counts.
        With ``sequence`` (a code of :func:`material_sequences`) only layouts of
        that material sequence are candidates: the best of those in the probed
        clusters, or of the whole final set where the probed clusters hold none.
        Returns (layouts [n_q, N_l, 2], Eq. 5 errors [n_q]).
        """
        dims = slice(None) if channel is None else slice(channel, None, 3)
        targets = np.atleast_2d(targets)[:, dims]
        exact = self.final_exact[:, dims]
        probed = self.nearest_clusters(targets, n_probe, dims)
        n_starts = 1 if sequence is not None else n_starts
        codes = material_sequences(self.final_layouts, len(self.materials))
        allowed = None if sequence is None else codes == sequence
        if allowed is not None and not allowed.any():
            raise ValueError(f"no layout of the gamut has the material sequence {sequence}")
        starts = self._starts(targets, exact, dims, probed, codes, n_starts, allowed)
        # Where fewer than n_starts sequences were found, a start repeats: it is refined once.
        first_time = np.ones(starts.shape, dtype=bool)
        for j in range(1, n_starts):
            first_time[:, j] = np.all(starts[:, :j] != starts[:, j : j + 1], axis=1)
        layouts = self.final_layouts[starts].reshape(-1, self.hardware.n_layers, 2)
        repeated = np.repeat(targets, n_starts, axis=0)
        errors = relative_errors(repeated, exact[starts.ravel()])
        if refine:
            todo = np.flatnonzero(first_time.ravel())
            layouts[todo], errors[todo] = self.refine(repeated[todo], layouts[todo], errors[todo], dims,
                                                      exact[starts.ravel()[todo]])
        errors = np.where(first_time, errors.reshape(len(targets), n_starts), np.inf)
        pick = np.argmin(errors, axis=1)
        layouts = layouts.reshape(len(targets), n_starts, self.hardware.n_layers, 2)
        return layouts[np.arange(len(targets)), pick], errors[np.arange(len(targets)), pick]

    def _starts(self, targets, exact, dims, probed, codes, n_starts: int, allowed) -> np.ndarray:
        """The refinement's starts [n_q, n_starts] (indices of final layouts) of :meth:`query`.

        Refinement moves boundaries but never changes materials: each target starts from the
        layout nearest to it (squared distance of the embedded ``exact`` spectra) of each of
        its ``n_starts`` best material sequences (``codes``) among the members of its
        ``probed`` clusters [n_q, n_probe] (with the mask ``allowed``, only those; where the
        probed clusters hold none, the nearest allowed layout of the whole set). Where fewer
        sequences are found, the starts repeat cyclically.
        """
        n_q = len(targets)
        # per cluster and sequence in it: (target, code, distance, layout) of the nearest member
        found = [(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0, dtype=np.int64))]
        pairs = np.argsort(probed.ravel(), kind="stable")
        bounds = np.searchsorted(probed.ravel()[pairs], np.arange(len(self.final_centres) + 1))
        for cluster in np.flatnonzero(np.diff(bounds)):
            members = self.cluster_members(cluster)
            if allowed is not None:
                members = members[allowed[members]]
            if members.size == 0:
                continue
            members = members[np.argsort(codes[members], kind="stable")]
            heads = np.flatnonzero(np.r_[True, np.diff(codes[members]) != 0])
            probing = pairs[bounds[cluster] : bounds[cluster + 1]] // probed.shape[1]
            for which in np.array_split(probing, max(1, probing.size * members.size // DISTANCE_CHUNK)):
                distance = _squared_distances(targets[which], exact[members], self.final_centres[cluster, dims])
                for head, tail in zip(heads, np.r_[heads[1:], members.size]):
                    nearest = members[head + np.argmin(distance[:, head:tail], axis=1)]
                    found.append((which, np.full(which.size, codes[nearest[0]]),
                                  np.sum((exact[nearest] - targets[which]) ** 2, axis=1), nearest))
        target, code, distance, layout = (np.concatenate(column) for column in zip(*found))
        order = np.lexsort((distance, code, target))  # the nearest of each sequence of each target ...
        target, code, distance, layout = target[order], code[order], distance[order], layout[order]
        nearest = np.ones(target.size, dtype=bool)
        nearest[1:] = (target[1:] != target[:-1]) | (code[1:] != code[:-1])
        target, distance, layout = target[nearest], distance[nearest], layout[nearest]
        order = np.lexsort((distance, target))  # ... the sequences of each target by that distance
        target, layout = target[order], layout[order]
        begin = np.searchsorted(target, np.arange(n_q))
        count = np.diff(np.r_[begin, target.size])
        starts = np.empty((n_q, n_starts), dtype=np.int64)
        some = count > 0
        for j in range(n_starts):
            starts[some, j] = layout[begin[some] + j % count[some]]
        if not some.all():  # only with ``allowed``: the nearest of all allowed layouts
            candidates = np.flatnonzero(allowed)
            lonely = np.flatnonzero(~some)
            distance = _squared_distances(targets[lonely], exact[candidates], exact[candidates].mean(axis=0))
            starts[lonely] = candidates[np.argmin(distance, axis=1)][:, None]
        return starts

    def nearest_clusters(self, targets: np.ndarray, count: int = 1, dims=slice(None)) -> np.ndarray:
        """The ``count`` final clusters nearest to each embedded target [n_q, D] by their representatives:
        indices [n_q, count] (in no particular order)."""
        centres = self.final_centres[:, dims]
        count = min(count, len(centres))
        distance = (np.sum(targets**2, axis=1)[:, None] - 2.0 * targets @ centres.T
                    + np.sum(centres**2, axis=1)[None, :])
        return np.argpartition(distance, count - 1, axis=1)[:, :count]

    def cluster_members(self, cluster: int) -> np.ndarray:
        """The indices of the final layouts (:attr:`final_layouts`) in ``cluster``."""
        if not hasattr(self, "_members"):
            order = np.argsort(self.final_labels, kind="stable")
            bounds = np.searchsorted(self.final_labels[order], np.arange(len(self.final_centres) + 1))
            self._members = [order[bounds[c] : bounds[c + 1]] for c in range(len(self.final_centres))]
        return self._members[cluster]

    def refine(self, targets, layouts, errors, dims=slice(None), spectra=None):
        """Pattern search on layer boundaries with exact Eq. 5 errors, batched over targets.

        Each round tries moving every inner boundary up and down by the
        target's current step (z steps), keeps the best improvement, and halves
        the step when nothing improves; it ends when the step falls below one z
        step. Every candidate keeps the constraints (minimal thickness, total).
        Targets near each other try the same layouts, round after round: each
        layout's spectrum is computed once (:class:`_LayoutSpectra`), and targets
        at the same layout and step share their candidates. ``spectra``: the
        embedded spectra of ``layouts`` where known.
        """
        hw = self.hardware
        layouts, errors = layouts.copy(), errors.copy()
        cache = _LayoutSpectra(self, dims)
        current = cache.rows(layouts, spectra)  # each target's layout as a row of the cache
        step = np.full(len(targets), 2 ** int(np.log2(max(hw.total_steps // 8, 1))))
        moves = np.zeros((2 * (hw.n_layers - 1), hw.n_layers), dtype=layouts.dtype)  # steps each move adds
        for boundary in range(hw.n_layers - 1):
            moves[2 * boundary, boundary : boundary + 2] = (1, -1)
            moves[2 * boundary + 1, boundary : boundary + 2] = (-1, 1)
        while True:
            idx = np.flatnonzero(step >= 1)
            if idx.size == 0:
                break
            # the candidates of each distinct (layout, step) of the active targets
            _, first, shared = np.unique(current[idx] * 64 + np.log2(step[idx]).astype(np.int64),
                                         return_index=True, return_inverse=True)
            shared = shared.ravel()  # each active target's (layout, step)
            cand = np.repeat(layouts[idx[first]][:, None], len(moves), axis=1)  # [n_pairs, n_moves, N_l, 2]
            cand[..., 1] += moves * step[idx[first]][:, None, None]
            present, steps = cand[..., 0] >= 0, cand[..., 1]
            valid = np.all(np.where(present, steps >= hw.min_steps, steps == 0), axis=-1)
            rows = np.zeros(valid.shape, dtype=np.int64)
            rows[valid] = cache.rows(cand[valid])
            # Each target's move by |c|^2 - 2 c.t (|c - t|^2 less |t|^2, which all its moves share: no array of
            # differences formed), then the chosen move's error exactly.
            err = np.empty((idx.size, len(moves)))
            for part in np.array_split(np.arange(idx.size), max(1, idx.size * len(moves) // ERROR_CHUNK)):
                tried = rows[shared[part]]
                dots = np.einsum("pmd,pd->pm", cache.table[tried], targets[idx[part]])
                err[part] = cache.norms[tried] - 2.0 * dots
            err[~valid[shared]] = np.inf
            pick = np.argmin(err, axis=1)
            chosen = rows[shared, pick]
            best = relative_errors(targets[idx], cache.table[chosen])
            best[~valid[shared, pick]] = np.inf
            improved = best < errors[idx] * (1.0 - 1e-12)
            better = np.flatnonzero(improved)
            layouts[idx[better]] = cand[shared[better], pick[better]]
            current[idx[better]] = chosen[better]
            errors[idx[better]] = best[better]
            step[idx[~improved]] //= 2
        self.counts["refine_spectra"] = self.counts.get("refine_spectra", 0) + cache.computed
        return layouts, errors

    # ----------------------------------------------------------------- persistence
    def save(self, path) -> None:
        header = {
            "materials": [m.to_dict() for m in self.materials],
            "hardware": self.hardware.to_config(),
            "settings": self.settings,
            "eta": self.eta,
            "counts": self.counts,
        }
        with io.atomic_path(path) as tmp:
            np.savez_compressed(
                tmp, header=np.array(json.dumps(header)), final_layouts=self.final_layouts,
                final_labels=self.final_labels, final_centres=self.final_centres,
            )

    @classmethod
    def load(cls, path) -> "Gamut":
        try:
            with np.load(path) as data:
                header = json.loads(str(data["header"]))
                arrays = {name: data[name] for name in ("final_layouts", "final_labels", "final_centres")}
        except (OSError, KeyError, ValueError) as error:
            raise io.InputError(f"{path}: not a gamut file ({error})") from error
        settings = dict(header["settings"])
        seed = settings.pop("seed")
        gamut = cls([Material.from_dict(m) for m in header["materials"]], Hardware(**header["hardware"]),
                    GamutSettings.from_config(settings), seed, header["eta"])
        gamut.final_layouts = arrays["final_layouts"]
        gamut.final_labels = arrays["final_labels"]
        gamut.final_centres = arrays["final_centres"]
        gamut.final_exact = gamut.embed_layouts(gamut.final_layouts)
        gamut.counts = header["counts"]
        return gamut


class _LayoutSpectra:
    """Embedded spectra (``dims`` of :meth:`Gamut.embed_layouts`) of the layouts seen so far, each computed once:
    :meth:`rows` gives each layout's row of :attr:`table`."""

    def __init__(self, gamut: Gamut, dims):
        self.gamut, self.dims = gamut, dims
        self.index: dict[bytes, int] = {}  # a layout's bytes -> its row
        self.table = np.zeros((0, gamut.final_exact[:, dims].shape[1]))
        self.norms = np.zeros(0)  # |spectrum|^2 of each row
        self.computed = 0  # spectra computed (not given)

    def rows(self, layouts: np.ndarray, spectra: np.ndarray | None = None) -> np.ndarray:
        """Rows [n] of :attr:`table` holding the spectra of layouts [n, N_l, 2]; new ones are taken from
        ``spectra`` [n, D'] where given, else computed."""
        if len(layouts) == 0:
            return np.zeros(0, dtype=np.int64)
        raw = np.ascontiguousarray(layouts).tobytes()
        width = len(raw) // len(layouts)
        before = len(self.index)
        rows = np.array([self.index.setdefault(raw[at : at + width], len(self.index))  # a new layout: the next row
                         for at in range(0, len(raw), width)], dtype=np.int64)
        if len(self.index) > before:
            if len(self.index) > len(self.table):
                grown = np.zeros((max(2 * len(self.table), len(self.index)), self.table.shape[1]))
                grown[:before] = self.table[:before]
                self.table = grown
                self.norms = np.concatenate([self.norms[:before], np.zeros(len(grown) - before)])
            new, first = np.unique(rows[rows >= before], return_index=True)
            first = np.flatnonzero(rows >= before)[first]
            if spectra is not None:
                self.table[new] = spectra[first]
            else:
                for part in np.array_split(np.arange(new.size), max(1, new.size // SPECTRA_CHUNK)):
                    self.table[new[part]] = self.gamut.embed_layouts(layouts[first[part]])[:, self.dims]
                self.computed += new.size
            self.norms[new] = np.einsum("nd,nd->n", self.table[new], self.table[new])
        return rows


def build_gamut(materials, hardware: Hardware, settings: GamutSettings, seed: int) -> Gamut:
    """The gamut of ``materials`` on ``hardware``; ``seed`` seeds the k-means."""
    etas = {float(m.eta) for m in materials}
    if len(etas) != 1:
        raise ValueError(f"the basis materials must share one refractive index, got {sorted(etas)}")
    return Gamut(materials, hardware, settings, seed, etas.pop()).build()


@dataclass(frozen=True)
class HomogeneousResult:
    """The layout chosen for a homogeneous target, as a volume, with its predicted profile and errors, and the
    error above which the target is out of the gamut (``homogeneous.warn_relative_error``)."""

    target: "object"
    layout: Layout
    volume: LayeredVolume
    predicted: RadialProfile
    relative_error: float
    spectral_relative_error: float
    warn_relative_error: float
    warnings: tuple[str, ...] = ()

    def to_dict(self) -> dict:
        names = self.volume.material_names
        return {
            "target": self.target.name,
            "layout": [{"material": names[m], "thickness_mm": round(steps * self.volume.voxel_mm[2], 9)}
                       for m, steps in self.layout],
            "relative_error": self.relative_error,
            "spectral_relative_error": self.spectral_relative_error,
            "out_of_gamut": {"share": float(self.relative_error > self.warn_relative_error),
                             "threshold": self.warn_relative_error},
            "warnings": list(self.warnings),
        }


def map_homogeneous(gamut: Gamut, target, settings: HomogeneousSettings) -> HomogeneousResult:
    """Map a homogeneous target (:class:`sssfab.targets.HomogeneousTarget`) to its best layout.

    The returned ``relative_error`` is Eq. 5 on the target's r grid, computed
    from :func:`sssfab.optics.layered_profile` of the chosen layout, independently
    of the frequency-domain search (whose own value is ``spectral_relative_error``).
    """
    spectrum = gamut.space.embed(target.spectrum(gamut.space.k))
    layouts, errors = gamut.query(spectrum[None], settings.n_probe, settings.n_starts)
    layout = tuple((int(m), int(steps)) for m, steps in layouts[0] if m >= 0)
    check_layout(layout, gamut.hardware, len(gamut.materials))
    mats = [gamut.materials[m] for m, _ in layout]
    predicted = RadialProfile(
        target.profile.r,
        optics.layered_profile(
            np.array([m.sigma_a for m in mats]), np.array([m.sigma_s_prime for m in mats]),
            np.array([steps for _, steps in layout]) * gamut.hardware.z_step_mm, target.profile.r, gamut.eta,
        ),
    )
    names = [m.name for m in gamut.materials]
    error = relative_error(target.profile, predicted)
    warnings = []
    if error > settings.warn_relative_error:
        channels = [name for name, value in zip("RGB", channel_errors(target.profile, predicted))
                    if value > settings.warn_relative_error]
        warnings.append(f"target '{target.name}' is outside the gamut of these materials on this machine: its best "
                        f"layout's error (Eq. 5) is {error:.3g} (homogeneous.warn_relative_error = "
                        f"{settings.warn_relative_error:g}); out of gamut in {len(channels)} of 3 channels "
                        f"({', '.join(channels) or 'none alone'})")
        log.warning("%s", warnings[-1])
    return HomogeneousResult(
        target=target, layout=layout, volume=LayeredVolume.homogeneous(layout, gamut.hardware, names),
        predicted=predicted, relative_error=error, spectral_relative_error=float(errors[0]),
        warn_relative_error=settings.warn_relative_error, warnings=tuple(warnings),
    )


def scattering_radius(sigma_a, sigma_s_prime, eta: float, fraction: float = 0.9) -> np.ndarray:
    """Radius (mm) holding ``fraction`` of a semi-infinite material's diffuse reflectance, per channel."""
    sigma_a, sigma_s_prime = np.atleast_1d(sigma_a), np.atleast_1d(sigma_s_prime)
    sigma_t = sigma_a + sigma_s_prime
    r = np.geomspace(1e-4, 1.0, 2000)[:, None] * (50.0 / np.sqrt(3.0 * sigma_a * sigma_t) + 50.0 / sigma_t)
    profile = np.stack([optics.dipole_profile(np.full(3, a), np.full(3, s), r[:, i], eta)[:, 0]
                        for i, (a, s) in enumerate(zip(sigma_a, sigma_s_prime))], axis=1)
    rings = np.diff(r, axis=0) * np.pi * (r[1:] * profile[1:] + r[:-1] * profile[:-1])  # trapezoids of 2 pi r R(r)
    cumulative = np.concatenate([np.zeros((1, r.shape[1])), np.cumsum(rings, axis=0)])
    return np.array([np.interp(fraction * cumulative[-1, i], cumulative[:, i], r[:, i]) for i in range(r.shape[1])])


@dataclass(frozen=True)
class GamutMap:
    """Membership of homogeneous grey materials in the gamut, per channel (paper Fig. 4).

    ``errors`` [3, n_s, n_a]: Eq. 5 of the best layout for a semi-infinite
    material with sigma_s_prime[i], sigma_a[j] (mm^-1) in that channel;
    ``inside``: errors below ``max_relative_error``; ``radius_mm`` [n_s, n_a]:
    the material's 90 percent scattering radius (below 1 mm it scatters little).
    """

    sigma_s_prime: np.ndarray
    sigma_a: np.ndarray
    errors: np.ndarray
    max_relative_error: float
    radius_mm: np.ndarray
    basis_sigma_s_prime: np.ndarray
    basis_sigma_a: np.ndarray

    @property
    def inside(self) -> np.ndarray:
        return self.errors < self.max_relative_error

    def save(self, path) -> None:
        with io.atomic_path(path) as tmp:
            np.savez_compressed(tmp, **{name: getattr(self, name) for name in self.__dataclass_fields__})

    @classmethod
    def load(cls, path) -> "GamutMap":
        with np.load(path) as data:
            arrays = {name: data[name] for name in cls.__dataclass_fields__}
        return cls(**dict(arrays, max_relative_error=float(arrays["max_relative_error"])))


def gamut_map(gamut: Gamut, settings: GamutMapSettings) -> GamutMap:
    """Map a grid of grey homogeneous materials per channel."""
    space = np.geomspace if settings.log_spacing else np.linspace
    sigma_s = space(*settings.sigma_s_prime, settings.n)
    sigma_a = space(*settings.sigma_a, settings.n)
    grid_s, grid_a = np.meshgrid(sigma_s, sigma_a, indexing="ij")
    grey = np.repeat(np.stack([grid_a.ravel(), grid_s.ravel()], axis=1)[:, :, None], 3, axis=2)
    spectra = np.stack([
        gamut.space.embed(optics.layered_spectrum(a[None], s[None], [np.inf], gamut.space.k, gamut.eta))
        for a, s in grey
    ])
    progress = Progress("gamut map", 3, "channels")
    errors = []
    for channel in range(3):
        errors.append(gamut.query(spectra, channel=channel)[1])
        progress.advance()
    errors = np.stack(errors).reshape(3, *grid_s.shape)
    log.info("gamut map: %d of %d grid points inside per channel", int((errors < settings.max_relative_error).sum() / 3),
             grid_s.size)
    return GamutMap(
        sigma_s_prime=sigma_s, sigma_a=sigma_a, errors=errors, max_relative_error=settings.max_relative_error,
        radius_mm=scattering_radius(grid_a.ravel(), grid_s.ravel(), gamut.eta).reshape(grid_s.shape),
        basis_sigma_s_prime=np.array([m.sigma_s_prime for m in gamut.materials]),
        basis_sigma_a=np.array([m.sigma_a for m in gamut.materials]),
    )
