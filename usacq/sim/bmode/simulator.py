"""B-mode ultrasound simulator: convolutional ray tracing through a scene's meshes.

:class:`UltrasoundSimulator` renders one frame per probe pose (``tcp2base``) and time:

1. **Rays.**  Every scan line casts one ray against the skin mesh (skin entry, skin
   exit, skin normal) and ``J`` elevation sub-rays against the bone meshes (first bone
   hit, 3-D smooth normal), in the rest frame of the scene (the breathing offset
   ``scene.offset(t)`` is taken off the rays, the meshes stay put and their
   intersectors are cached).
2. **Tissue along the beam.**  From the skin entry the scene's tissue layers
   (thickness along the skin normal, so ``t / cos(beta)`` along a beam at ``beta`` to
   it) fill the line down to the bone.  A probe face below the undeformed skin (a
   push of ``delta``) compresses the layers between face and bone like springs in
   series (layer ``i`` shortens by ``sigma t_i / E_i``, ``sigma = delta /
   sum(t_i / E_i)``); the bone does not move.  Each depth sample maps back to its rest
   position in the tissue, where the tissue-fixed scatterer field
   (:class:`~usacq.sim.bmode.speckle.ScattererField`) gives its complex amplitude,
   scaled by the layer's echogenicity.  A coupling gap of more than ``gel_gap`` between
   face and skin (the face lifted off) leaves the line without signal.
3. **Surfaces.**  Layer interfaces (fascia) and the bone return the specular and
   diffuse echo of :func:`~usacq.sim.bmode.reflection.surface_echo` (mirror ray vs
   receive aperture, Kirchhoff roughness, Lambertian diffuse part), with intensity
   reflection coefficients from the acoustic impedances.  Below a bone hit the sub-ray
   carries no energy: the acoustic shadow.
4. **Image formation.**  Two-way attenuation ``exp(-2 alpha f s)`` (dB/cm/MHz per
   layer), convolution with the pulse-echo PSF (axial Gaussian envelope of the Gabor
   pulse, depth-dependent lateral Gaussian), electronic noise, envelope ``|.|`` of the
   complex (analytic) signal, time-gain compensation, log compression to
   ``dynamic_range_db``, scan conversion into the Cartesian image.
5. **Ground truth** from the geometry: the visible bone surface per column, the
   annotated band around it, ``G_l`` / ``G_r``, and the same for all bone regardless of
   visibility.

Amplitudes are normalised so that a perfect specular reflector (R = 1) at normal
incidence, filling the aperture, at the transmit focus and with its attenuation
compensated by the TGC, has envelope 1 (0 dB; white at ``gain_db = 0``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import trimesh
from numpy.typing import ArrayLike, NDArray

from usacq.geometry import as_transform
from usacq.rig import ProbeGeometry
from usacq.sim.bmode.config import BModeConfig, BModeFrame, check_number
from usacq.sim.bmode.ground_truth import band_mask, column_extent, surface_rows
from usacq.sim.bmode.probe import BeamSet, ImageGrid, ProbeModel
from usacq.sim.bmode.psf import Pulse, lateral_kernels, lateral_sigma
from usacq.sim.bmode.raycast import MeshCaster
from usacq.sim.bmode.reflection import ReceiveAperture, intensity_reflection, surface_echo
from usacq.sim.bmode.speckle import ScattererField
from usacq.sim.scenes import Scene

__all__ = ["UltrasoundSimulator"]

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]


@dataclass(eq=False)
class _Trace:
    """Ray-casting results of one frame (rest frame of the scene; L lines, J sub-rays)."""

    rot: F64  # (3, 3) tcp -> base rotation
    o: F64  # (L, 3) line origins
    d: F64  # (L, 3) line directions
    sd: F64  # (L, J, 3) sub-ray directions
    s_entry: F64  # (L,) skin entry along the line (m; < 0: face pushed in; inf: none)
    s_exit: F64  # (L,) skin exit (inf: none)
    coupled: NDArray[np.bool_]  # (L,)
    skin_n: F64  # (L, 3) skin normal at the entry, towards the probe
    cos_beta: F64  # (L,) cos of the beam angle to the skin normal
    bone_pts: F64  # (L, J, 3)
    bone_n: F64  # (L, J, 3)
    bone_hit: NDArray[np.bool_]  # (L, J)
    s_bone: F64  # (L, J) depth along the line of each sub-ray's bone hit (inf: none)
    bone_intensity: F64 | None = None  # (L,) mean returned bone intensity over the slice
    bone_above: NDArray[np.intp] | None = None  # (L,) layer just above the bone


@dataclass(eq=False)
class _Layout:
    """Compressed tissue layers along the lines (n depth samples, K layers)."""

    bounds: F64  # (K + 1, L) compressed boundaries (the last: bone or end of tissue)
    start: F64  # (L,) top of the tissue (0 when the face is pushed in)
    deeper: list[F32] = field(default_factory=list)  # K - 1 of (n, L): 1 in layer k or deeper
    none: NDArray[np.bool_] = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))
    s_rest: F32 = field(default_factory=lambda: np.zeros((0, 0), dtype=np.float32))


def _concatenate(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    out = trimesh.util.concatenate(meshes)
    if not isinstance(out, trimesh.Trimesh):
        raise ValueError(f"bone meshes: expected triangle meshes, got {type(out).__name__}")
    return out


def _resolve_probe(probe: ProbeModel | ProbeGeometry | str) -> ProbeModel:
    if isinstance(probe, ProbeModel):
        return probe
    if isinstance(probe, ProbeGeometry):
        return ProbeModel.from_geometry(probe)
    if isinstance(probe, str):
        return ProbeModel.by_name(probe)
    raise ValueError(f"probe: expected a ProbeModel, ProbeGeometry or name, got {probe!r}")


class UltrasoundSimulator:
    """B-mode frames of a scene seen by a probe.

    Parameters
    ----------
    scene : Scene
        From :func:`usacq.sim.scenes.load_scene`.
    probe : ProbeModel, ProbeGeometry or {"linear", "convex"}
    config : BModeConfig, optional
    seed : int
        Seeds the tissue scatterers (the same seed gives the same tissue) and the
        electronic noise (a function of the seed and the frame time).

    Notes
    -----
    Construction precomputes the beams, kernels, scan-conversion map and the mesh
    intersectors; :meth:`frame` is then a pure function of ``(tcp2base, t)``.
    """

    def __init__(
        self,
        scene: Scene,
        probe: ProbeModel | ProbeGeometry | str = "linear",
        config: BModeConfig | None = None,
        seed: int = 0,
    ) -> None:
        if not isinstance(scene, Scene):
            raise ValueError(f"scene: expected a Scene, got {type(scene).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
            raise ValueError(f"seed: expected an integer, got {seed!r}")
        cfg = BModeConfig() if config is None else config
        if not isinstance(cfg, BModeConfig):
            raise ValueError(f"config: expected a BModeConfig, got {type(cfg).__name__}")
        self.scene = scene
        self.probe = _resolve_probe(probe)
        self.config = cfg
        self.seed = int(seed)
        pr = self.probe
        self.frequency = cfg.frequency or pr.center_frequency
        self.depth = cfg.depth or pr.depth
        lines = cfg.lines or 2 * pr.elements
        self.pulse = Pulse(self.frequency, cfg.fractional_bandwidth, cfg.speed_of_sound)
        self.beams: BeamSet = pr.beams(lines, cfg.elevation_rays, self.frequency)
        # depth sampling: display samples at about the row spacing, internal samples
        # an integer factor finer (at most sigma_z / axial_oversampling apart)
        probe_grid = ImageGrid.build(pr, cfg.height, cfg.width, self.depth, lines, cfg.height)
        n_disp = max(8, int(round(self.depth / probe_grid.dy)))
        k = max(1, math.ceil(self.depth / n_disp / (self.pulse.sigma_z / cfg.axial_oversampling)))
        self.decimation = k
        self.samples = k * n_disp
        self.spacing = self.depth / self.samples
        self.grid: ImageGrid = ImageGrid.build(pr, cfg.height, cfg.width, self.depth, lines, n_disp)
        s = (np.arange(self.samples) + 0.5) * self.spacing
        self._s = s
        self._s32 = s.astype(np.float32)
        # PSF
        self._axial = self.pulse.envelope_kernel(self.spacing).astype(np.float32)
        focus = cfg.transmit_focus or 0.5 * self.depth
        self.transmit_focus = focus
        max_ap = pr.max_active_elements * pr.pitch
        self._aperture = ReceiveAperture(
            cfg.receive_f_number, 4 * pr.pitch, max_ap, pr.element_height, pr.aperture
        )
        sig = lateral_sigma(
            s,
            self.pulse.wavelength,
            focus,
            cfg.transmit_f_number,
            cfg.receive_f_number,
            max_ap,
            4 * pr.pitch,
        )
        if pr.kind == "linear":
            line_sp = np.full_like(s, pr.aperture / lines)
        else:
            line_sp = (pr.radius + s) * (pr.field_of_view / lines)
        self._lateral = lateral_kernels(sig / line_sp)
        # the lateral kernel is applied per band of rows (piecewise constant in depth)
        band = 8
        self._lateral_bands = [
            (
                i0,
                min(i0 + band, self.samples),
                self._lateral[min(i0 + band // 2, self.samples - 1)][None, :].astype(np.float32),
            )
            for i0 in range(0, self.samples, band)
        ]
        i_f = int(np.clip(round(focus / self.spacing - 0.5), 0, self.samples - 1))
        self._lat_energy = (self._lateral**2).sum(axis=1)  # sum g^2 per depth
        ax_energy = float((self._axial.astype(np.float64) ** 2).sum())
        self._ax_energy = ax_energy
        ref = 10.0 ** (cfg.tissue_backscatter_db / 10.0)
        self._tissue_scale = math.sqrt(ref / (ax_energy * self._lat_energy[i_f]))
        # speckle
        cell = cfg.speckle_cell or float(np.clip(line_sp[i_f], self.spacing, 3.0 * self.spacing))
        self.speckle = ScattererField(self.seed, cell, table_bits=16)
        self._patches = ScattererField(self.seed + 7919, 3e-3, table_bits=12)
        self._undulation = ScattererField(self.seed + 104729, 2e-3, table_bits=12)
        # gains
        f_mhz = self.frequency * 1e-6
        tgc = cfg.tgc_db_per_cm
        if tgc is None:
            tgc = 2.0 * cfg.nominal_attenuation * f_mhz
        tgc_db = np.minimum(tgc * s * 100.0, cfg.tgc_max_db)
        self._tgc = (10.0 ** ((tgc_db + cfg.gain_db) / 20.0)).astype(np.float32)
        noise_sd = math.sqrt(10.0 ** (cfg.noise_db / 10.0) * 0.5)
        rng = np.random.default_rng([self.seed, 2])
        g = rng.standard_normal((2, self.samples + 64, lines + 64), dtype=np.float32)
        self._noise = (noise_sd * (g[0] + 1j * g[1])).astype(np.complex64)
        # tissue layers of the scene
        tl = scene.tissue.layers
        self._layer_names = tuple(la.name for la in tl)
        ac = [cfg.layer(name) for name in self._layer_names]
        self._thick = np.array([la.thickness for la in tl[:-1]], dtype=np.float64)
        self._modulus = np.array([la.youngs_modulus for la in tl], dtype=np.float64)
        self._echo_amp = np.array([10.0 ** (a.echogenicity_db / 20.0) for a in ac] + [0.0])
        self._echo_amp32 = self._echo_amp.astype(np.float32)
        self._striation32 = np.array([a.striation for a in ac], dtype=np.float32)
        # septa profile along the depth below the skin: thin Gaussian lines at random
        # depths (mean spacing 1.2 mm), tissue-fixed through the rest depth
        srng = np.random.default_rng([self.seed, 3])
        zmax = float(scene.tissue.max_depth) + self.depth + 0.02
        self._septa_dz = max(self.spacing, zmax / 30000.0)  # cv2.remap wants < 32767 columns
        nz = int(zmax / self._septa_dz) + 2
        zz = np.arange(nz) * self._septa_dz
        prof = np.zeros(nz)
        for zc in np.cumsum(srng.exponential(1.2e-3, int(zmax / 1.2e-3 * 2) + 8)):
            if zc > zmax:
                break
            sel = np.abs(zz - zc) < 0.3e-3
            prof[sel] += srng.uniform(0.3, 1.0) * np.exp(-0.5 * ((zz[sel] - zc) / 90e-6) ** 2)
        # a two-row image: a linear lookup table for cv2.remap
        self._septa = np.repeat(np.minimum(prof, 1.0)[None, :], 2, axis=0).astype(np.float32)
        # cortical echo tail: causal kernel delta + level exp(-m ds / tail)
        if cfg.bone_tail > 0 and cfg.bone_tail_level > 0:
            m = np.arange(1, max(2, int(math.ceil(3.0 * cfg.bone_tail / self.spacing))) + 1)
            tail = np.concatenate(
                [[1.0], cfg.bone_tail_level * np.exp(-m * self.spacing / cfg.bone_tail)]
            )
        else:
            tail = np.array([1.0])
        self._tail = tail[::-1].astype(np.float32)[:, None]  # correlation kernel, anchor last
        # two-way amplitude attenuation per sample (nepers, <= 0); index K: no tissue
        att_db = np.array([2.0 * a.attenuation * f_mhz * 100.0 for a in ac] + [0.0])
        self._att_np_per_m = (-att_db[:-1] * math.log(10.0) / 20.0).astype(np.float32)
        self._impedance = np.array([a.impedance for a in ac])
        self._max_depth = float(scene.tissue.max_depth)
        # meshes (rest frame) and their intersectors
        skin = scene.skin_mesh_at(0.0, breathing=False)
        self._skin = MeshCaster(skin, cfg.engine)
        self._skin_fn = np.asarray(skin.face_normals, dtype=np.float64)
        bones = list(scene.bone_meshes().values())
        self._bones = MeshCaster(_concatenate(bones), cfg.engine) if bones else None
        # per-line receive axes in {tcp}
        b = self.beams
        if pr.kind == "linear":
            self._elem_pos = b.origins[:, 0].copy()
        else:
            self._elem_pos = pr.radius * b.angles
        self._line_spacing = line_sp

    # ------------------------------------------------------------------ public
    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` of the output image."""
        return self.config.height, self.config.width

    def frame(self, tcp2base: ArrayLike, t: float = 0.0) -> BModeFrame:
        """Render the frame seen at ``tcp2base`` at time ``t``.

        Parameters
        ----------
        tcp2base : (4, 4) array_like
            Probe pose (A2B, metres).
        t : float, s
            Scene time (breathing) and timestamp; also keys the electronic noise.
        """
        pose = as_transform(tcp2base, "tcp2base")
        ts = check_number(t, "t")
        assert ts is not None
        geo = self._trace(pose, ts)
        cplx = self._echo_map(geo)
        env = self._envelope(cplx, ts)
        image = self._display(env)
        gt = self._ground_truth(geo)
        for a in (image, pose, env):
            a.setflags(write=False)
        i2t = self.grid.image2tcp
        return BModeFrame(
            image=image,
            pixel_spacing=(self.grid.dx, self.grid.dy),
            image2tcp=i2t,
            tcp2base=pose,
            timestamp=ts,
            bone_rows=gt[0],
            bone_mask=gt[1],
            g_left=gt[2],
            g_right=gt[3],
            full_bone_rows=gt[4],
            full_bone_mask=gt[5],
            bone_contrast_db=gt[6],
            coupled=gt[7],
            envelope=env if self.config.keep_envelope else None,
        )

    # ------------------------------------------------------------------ stages
    def _trace(self, pose: F64, t: float) -> _Trace:
        """Rays against skin and bones; tissue layout along every line."""
        cfg, b = self.config, self.beams
        rot = pose[:3, :3]
        org = pose[:3, 3] - self.scene.offset(t)
        rest = np.eye(4)
        rest[:3, :3] = rot
        rest[:3, 3] = org
        o = b.origins @ rot.T + org
        d = b.directions @ rot.T
        n_lines = b.lines
        depth = self.depth
        # --- skin: entry and exit along each line
        back = 0.02
        sk = self._skin.cast(o - back * d, d, back + depth, n_hits=2, frame2world=rest)
        t1, t2 = sk.t[:, 0] - back, sk.t[:, 1] - back
        f1 = sk.face[:, 0]
        entering = np.einsum("ij,ij->i", self._skin_fn[np.maximum(f1, 0)], d) < 0
        has = f1 >= 0
        s_entry = np.where(has & entering, t1, np.where(has, -back, np.inf))
        s_exit = np.where(has & entering, t2, np.where(has, t1, np.inf))
        coupled = np.isfinite(s_entry) & (s_entry <= cfg.gel_gap)
        skin_n = sk.normals[:, 0]  # towards the probe
        cos_beta = np.clip(-np.einsum("ij,ij->i", skin_n, d), 0.2, 1.0)
        cos_beta = np.where(has & entering, cos_beta, 1.0)
        skin_n = np.where((has & entering)[:, None], skin_n, -d)
        # --- bones: first hit of each elevation sub-ray
        n_sub = b.sub_rays
        so = b.sub_origins.reshape(-1, 3) @ rot.T + org
        sd = b.sub_directions.reshape(-1, 3) @ rot.T
        if self._bones is not None:
            bh = self._bones.cast(so, sd, 1.2 * depth, n_hits=1, frame2world=rest, front_only=True)
            pts = bh.points[:, 0].reshape(n_lines, n_sub, 3)
            nrm = bh.normals[:, 0].reshape(n_lines, n_sub, 3)
            hit = (bh.face[:, 0] >= 0).reshape(n_lines, n_sub)
        else:
            pts = np.zeros((n_lines, n_sub, 3))
            nrm = np.zeros((n_lines, n_sub, 3))
            hit = np.zeros((n_lines, n_sub), dtype=bool)
        s_bone = np.einsum("ljk,lk->lj", pts - o[:, None, :], d)
        top = np.maximum(np.where(np.isfinite(s_entry), s_entry, 0.0), 0.0)
        hit &= (s_bone > top[:, None]) & (s_bone < depth) & (s_bone < s_exit[:, None] + 1e-3)
        s_bone = np.where(hit, s_bone, np.inf)
        return _Trace(
            rot=rot,
            o=o,
            d=d,
            sd=sd.reshape(n_lines, n_sub, 3),
            s_entry=s_entry,
            s_exit=s_exit,
            coupled=coupled,
            skin_n=skin_n,
            cos_beta=cos_beta,
            bone_pts=pts,
            bone_n=nrm,
            bone_hit=hit,
            s_bone=s_bone,
        )

    def _layout(self, geo: _Trace) -> _Layout:
        """Compressed layer boundaries along every line and per-sample layer masks.

        ``none`` marks samples without tissue (gel gap, under the bone, beyond the skin
        exit, uncoupled lines); ``s_rest`` is the rest-frame depth along the line of each
        sample's tissue.
        """
        s_entry = np.where(np.isfinite(geo.s_entry), geo.s_entry, 0.0)
        coupled = geo.coupled
        cos_b = geo.cos_beta
        s_b = geo.s_bone[:, self.beams.center_ray]
        n_lines = s_entry.shape[0]
        # rest boundaries along the line, clipped to [s_entry, end]
        end = np.where(np.isfinite(s_b), s_b, s_entry + self._max_depth / cos_b)
        cum = np.concatenate([[0.0], np.cumsum(self._thick), [np.inf]])
        rest_b = np.minimum(s_entry[None, :] + cum[:, None] / cos_b[None, :], end[None, :])
        length = np.diff(rest_b, axis=0)  # (K, L)
        start = np.maximum(s_entry, 0.0)
        push = np.minimum(np.maximum(-s_entry, 0.0), 0.9 * np.maximum(end - s_entry, 0.0))
        # springs in series between the face and the (rigid) bone
        compliance = length / self._modulus[:, None]
        sigma = push / np.maximum(compliance.sum(axis=0), 1e-30)
        comp = np.maximum(length - sigma[None, :] * compliance, 0.05 * length)
        total = np.maximum(end - start, 0.0)
        comp *= (total / np.maximum(comp.sum(axis=0), 1e-30))[None, :]
        bounds = start[None, :] + np.vstack([np.zeros((1, n_lines)), np.cumsum(comp, axis=0)])
        # rest depth in layer k: s_rest = a_k + c_k s (maps its compressed span to its rest span)
        c = length / np.maximum(comp, 1e-30)
        a = rest_b[:-1] - bounds[:-1] * c
        s = self._s32[:, None]
        b32 = bounds.astype(np.float32)
        a32, c32 = a.astype(np.float32), c.astype(np.float32)
        s_rest = a32[0][None, :] + c32[0][None, :] * s
        deeper = []
        for k in range(1, a.shape[0]):
            m = (s >= b32[k][None, :]).astype(np.float32)
            deeper.append(m)
            s_rest += m * ((a32[k] - a32[k - 1])[None, :] + (c32[k] - c32[k - 1])[None, :] * s)
        below = s >= b32[-1][None, :]
        s_rest = np.where(below, s, s_rest)  # under the stack: uncompressed
        none = (s < b32[0][None, :]) | (below & np.isfinite(s_b)[None, :])
        none |= (s >= geo.s_exit.astype(np.float32)[None, :]) | ~coupled[None, :]
        return _Layout(bounds=bounds, start=start, deeper=deeper, none=none, s_rest=s_rest)

    def _wavy(
        self, pts: NDArray[np.float64], nrm: NDArray[np.float64], rms: float
    ) -> NDArray[np.float64]:
        """Normals tilted by a smooth tissue-fixed random field of RMS angle ``rms``."""
        v = self._undulation.smooth(pts, fields=3)
        v -= np.einsum("...i,...i->...", v, nrm)[..., None] * nrm
        out = nrm + (rms / math.sqrt(2.0)) * v  # two tangential components
        return out / np.linalg.norm(out, axis=-1, keepdims=True)

    def _per_layer(self, values: NDArray[np.float32], lay: _Layout) -> NDArray[np.float32]:
        """A per-layer constant at every sample (0 where there is no tissue), (n, L) float32."""
        out = np.full((self.samples, len(lay.start)), values[0], dtype=np.float32)
        for k, m in enumerate(lay.deeper, start=1):
            out += m * np.float32(values[k] - values[k - 1])
        out[lay.none] = 0.0
        return out

    def _layer_at(self, lay: _Layout, s: NDArray[np.float64]) -> NDArray[np.intp]:
        """Layer index at depth ``s`` of each line (clipped to the layers), (L,)."""
        b = lay.bounds[1:-1]  # inner boundaries (K - 1, L)
        return (np.where(np.isfinite(s), s, 0.0)[None, :] >= b).sum(axis=0).astype(np.intp)

    def _septa_gain(self, geo: _Trace, lay: _Layout) -> F32:
        """``1 + striation_k septa(z) patch(p)``: bright septa parallel to the skin.

        ``z`` is the rest depth below the skin; ``patch`` in [0, 1] is a coarse (3 mm)
        tissue-fixed random field that breaks the septa into segments.
        """
        s_entry = np.where(np.isfinite(geo.s_entry), geo.s_entry, 0.0)
        scale = (geo.cos_beta / self._septa_dz).astype(np.float32)[None, :]
        idx = lay.s_rest - s_entry.astype(np.float32)[None, :]
        idx *= scale  # rest depth below the skin, in table samples
        zeros = np.zeros_like(idx)
        septa = cv2.remap(self._septa, idx, zeros, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        # coarse patches on a sub-sampled grid, linearly interpolated
        sub = lay.s_rest[::16, ::8]
        o, d = geo.o[::8], geo.d[::8]
        pts = o[None, :, :] + sub[..., None].astype(np.float64) * d[None, :, :]
        patch = np.clip(np.abs(self._patches.sample(pts)) - 0.3, 0.0, 1.0).astype(np.float32)
        size = (idx.shape[1], idx.shape[0])
        gain: F32 = np.asarray(cv2.resize(patch, size, interpolation=cv2.INTER_LINEAR), np.float32)
        gain *= septa
        gain *= self._per_layer(self._striation32, lay)
        gain += np.float32(1.0)
        return gain

    def _attenuation(self, lay: _Layout, s: F32 | F64) -> F32 | F64:
        """Two-way attenuation at depths ``s`` along each line, nepers (<= 0).

        ``-sum_k alpha_k |[b_k, b_k+1] cap [0, s]|`` for the piecewise-constant layer
        attenuations (the deepest layer continues below the stack); ``s`` broadcasts
        against ``(L,)``.
        """
        a = self._att_np_per_m
        b = lay.bounds.astype(s.dtype)
        out = a[0] * np.maximum(s - b[0], 0.0)
        for k in range(1, a.shape[0]):
            out += (a[k] - a[k - 1]) * np.maximum(s - b[k], 0.0)
        return out

    def _echo_map(self, geo: _Trace) -> NDArray[np.complex64]:
        """Complex reflectivity map (depth samples x lines) convolved with the PSF."""
        cfg, b = self.config, self.beams
        n, n_lines = self.samples, b.lines
        lay = self._layout(geo)
        bounds, start = lay.bounds, lay.start
        o, d = geo.o, geo.d
        # acoustic shadow: fraction of the slice not yet blocked by bone
        s_b = geo.s_bone
        w = b.sub_weights
        s32 = self._s32[:, None]
        shadow = np.ones((n, n_lines), dtype=np.float32)
        if np.any(geo.bone_hit):
            fin = s_b[np.isfinite(s_b)]
            lo = int(np.clip(fin.min() / self.spacing - 1, 0, n))
            hi = int(np.clip(fin.max() / self.spacing + 1, lo, n))
            band = shadow[lo:hi]
            for j in range(b.sub_rays):
                band -= np.float32(w[j]) * (s32[lo:hi] >= s_b[:, j][None, :].astype(np.float32))
            shadow[hi:] = (1.0 - (w[None, :] * np.isfinite(s_b)).sum(axis=1))[None, :]
        # tissue scatterers at their rest positions: echogenicity, septa, shadow and the
        # two-way attenuation down to each sample
        amp = self._per_layer(self._echo_amp32 * np.float32(self._tissue_scale), lay)
        amp *= shadow
        if np.any(self._striation32 > 0):
            amp *= self._septa_gain(geo, lay)
        att = self._attenuation(lay, s32)
        np.exp(att, out=att)
        amp *= att
        cmap = self.speckle.sample_lines(o, d, lay.s_rest)
        cmap *= amp
        # layer interfaces (fascia): specular echo off planes parallel to the skin
        rot = geo.rot
        ex = self.beams.tangents @ rot.T
        ey = np.broadcast_to(rot[:, 1], ex.shape)
        coupled = geo.coupled
        for k in range(1, len(self._layer_names)):
            sk = bounds[k]
            ok = coupled & (sk > start) & (sk < bounds[-1] - 1e-6) & (sk < self.depth)
            ok &= sk < geo.s_exit
            if not np.any(ok):
                continue
            r_int = float(intensity_reflection(self._impedance[k - 1], self._impedance[k]))
            echo = surface_echo(
                o + sk[:, None] * d,
                geo.skin_n,
                d,
                o,
                ex,
                ey,
                d,
                self._elem_pos,
                self._aperture,
                self.pulse.wavenumber,
                0.0,
                cfg.interface_facet_slope,
            )
            ai = np.sqrt(r_int * echo.specular) * _shadow_at(shadow, sk, self.spacing)
            ai *= np.exp(self._attenuation(lay, sk))
            self._deposit(cmap, sk, ai.astype(np.complex64), ok)
        # bone: specular + diffuse per elevation sub-ray
        hit = geo.bone_hit
        if np.any(hit):
            pts, nrm, sd = geo.bone_pts, geo.bone_n, geo.sd
            if cfg.bone_waviness > 0:
                nrm = self._wavy(pts, nrm, cfg.bone_waviness)
            first = np.min(s_b, axis=1)
            above = self._layer_at(lay, first - self.spacing)
            r_b = intensity_reflection(self._impedance[above], cfg.bone_impedance)  # (L,)
            echo = surface_echo(
                pts,
                nrm,
                sd,
                o[:, None, :],
                ex[:, None, :],
                ey[:, None, :],
                d[:, None, :],
                self._elem_pos[:, None],
                self._aperture,
                self.pulse.wavenumber,
                cfg.bone_roughness,
                cfg.bone_facet_slope,
            )
            g = self.speckle.sample(pts, salt=1)
            a: NDArray[np.complex128] = w[None, :] * (
                np.sqrt(r_b[:, None] * echo.specular) + np.sqrt(r_b[:, None] * echo.diffuse) * g
            )
            geo.bone_intensity = (
                w[None, :] * r_b[:, None] * (echo.specular + echo.diffuse) * hit
            ).sum(axis=1)
            geo.bone_above = above
            ok = hit & coupled[:, None]
            s_fin = np.where(ok, s_b, 0.0)
            a *= np.exp(self._attenuation(lay, s_fin.T)).T
            self._deposit_bone(cmap, s_b, a.astype(np.complex64), ok)
        # PSF: axial envelope, then the depth-dependent lateral profile
        re = cmap.view(np.float32).reshape(n, n_lines, 2)
        re = cv2.filter2D(re, -1, self._axial[:, None], borderType=cv2.BORDER_CONSTANT)  # type: ignore[assignment]
        out = np.empty((n, n_lines, 2), dtype=np.float32)
        for i0, i1, kern in self._lateral_bands:
            out[i0:i1] = cv2.filter2D(re[i0:i1], -1, kern, borderType=cv2.BORDER_CONSTANT)
        return out.view(np.complex64).reshape(n, n_lines)

    def _deposit_bone(
        self, cmap: NDArray[np.complex64], s: F64, a: NDArray[np.complex64], ok: NDArray[np.bool_]
    ) -> None:
        """Bone echoes of all sub-rays plus the cortical tail, added into ``cmap``."""
        if not np.any(ok):
            return
        m = self._tail.shape[0] - 1
        rows = (s[ok] / self.spacing - 0.5).astype(np.intp)
        lo = max(int(rows.min()) - 1, 0)
        hi = min(int(rows.max()) + m + 3, self.samples)
        band = np.zeros((hi - lo, cmap.shape[1]), dtype=np.complex64)
        for j in range(s.shape[1]):
            self._deposit(band, s[:, j] - lo * self.spacing, a[:, j], ok[:, j])
        if m > 0:
            br = band.view(np.float32).reshape(hi - lo, cmap.shape[1], 2)
            br = cv2.filter2D(br, -1, self._tail, anchor=(0, m), borderType=cv2.BORDER_CONSTANT)  # type: ignore[assignment]
            band = np.ascontiguousarray(br).view(np.complex64).reshape(hi - lo, cmap.shape[1])
        cmap[lo:hi] += band

    def _deposit(
        self,
        cmap: NDArray[np.complex64],
        s: NDArray[np.float64],
        a: NDArray[np.complex64],
        ok: NDArray[np.bool_],
    ) -> None:
        """Add amplitudes ``a`` at depths ``s`` (linear split between two samples)."""
        cols = np.flatnonzero(ok & np.isfinite(s))
        if cols.size == 0:
            return
        x = s[cols] / self.spacing - 0.5
        i0 = np.floor(x).astype(np.intp)
        f = (x - i0).astype(np.float32)
        n = cmap.shape[0]
        for idx, wgt in ((i0, 1.0 - f), (i0 + 1, f)):
            good = (idx >= 0) & (idx < n)
            np.add.at(cmap, (idx[good], cols[good]), a[cols[good]] * wgt[good])

    def _envelope(self, cmap: NDArray[np.complex64], t: float) -> NDArray[np.float32]:
        """Electronic noise and ``|.|``: the envelope on the beam grid (before TGC).

        The noise is a window of a pre-drawn white complex Gaussian block at an offset
        drawn from ``(seed, t)``: white within a frame, different from frame to frame.
        """
        key = int(round(t * 1e6)) & 0x7FFFFFFFFFFF
        rng = np.random.default_rng([self.seed, 1, key])
        n, n_lines = cmap.shape
        blk = self._noise
        i = int(rng.integers(0, blk.shape[0] - n + 1))
        j = int(rng.integers(0, blk.shape[1] - n_lines + 1))
        x = cmap + blk[i : i + n, j : j + n_lines]
        return np.abs(x)

    def _display(self, env: NDArray[np.float32]) -> NDArray[np.uint8]:
        """TGC, decimation to display samples, log compression, scan conversion."""
        cfg = self.config
        e = env * self._tgc[:, None]
        k = self.decimation
        if k > 1:
            e = np.sqrt((e * e).reshape(-1, k, e.shape[1]).mean(axis=1))
        dr = cfg.dynamic_range_db
        grey = (20.0 * np.log10(np.maximum(e, 1e-12)) + dr) * np.float32(255.0 / dr)
        np.clip(grey, 0.0, 255.0, out=grey)
        g = self.grid
        img = cv2.remap(
            grey.astype(np.float32),
            g.map_line,
            g.map_sample,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        img = np.rint(img)
        img[~g.inside] = 0
        return img.astype(np.uint8)

    def _ground_truth(self, geo: _Trace) -> tuple:  # type: ignore[type-arg]
        """Visible and full bone curves, masks, extents, contrast and coupling per column."""
        cfg, b, g = self.config, self.beams, self.grid
        jc = b.center_ray
        s_c = geo.s_bone[:, jc]
        valid = np.isfinite(s_c)
        pts_tcp = b.origins + b.directions * np.where(valid, s_c, 0.0)[:, None]
        rc = g.tcp_to_pixel(pts_tcp)
        line_rows, line_cols = rc[:, 0], rc[:, 1]
        # contrast of the bone echo over the tissue speckle at that depth
        contrast = np.full(b.lines, np.nan)
        if geo.bone_intensity is not None and geo.bone_above is not None and np.any(valid):
            above = geo.bone_above
            idx = np.clip(
                (np.where(valid, s_c, 0.0) / self.spacing).astype(np.intp), 0, self.samples - 1
            )
            tissue = (self._tissue_scale**2) * self._echo_amp[above] ** 2 * self._ax_energy
            tissue = tissue * self._lat_energy[idx]
            with np.errstate(divide="ignore"):
                c = 10.0 * np.log10(
                    np.maximum(geo.bone_intensity, 1e-30) / np.maximum(tissue, 1e-30)
                )
            contrast = np.where(valid, c, np.nan)
        coupled = geo.coupled
        visible = valid & coupled & (np.nan_to_num(contrast, nan=-np.inf) >= cfg.visibility_db)
        gap = np.linalg.norm(np.diff(pts_tcp, axis=0), axis=1)
        sp = self._line_spacing[
            np.clip((np.where(valid, s_c, 0.0) / self.spacing).astype(np.intp), 0, self.samples - 1)
        ]
        near = gap <= np.maximum(2e-3, 3.0 * np.maximum(sp[:-1], sp[1:]))
        half = 0.5 * cfg.annotation_thickness / g.dy
        rows_vis = surface_rows(
            line_cols, line_rows, visible, visible[:-1] & visible[1:] & near, g.width
        )
        rows_all = surface_rows(line_cols, line_rows, valid, valid[:-1] & valid[1:] & near, g.width)
        mask_vis = band_mask(rows_vis, g.height, half)
        mask_all = band_mask(rows_all, g.height, half)
        gl, gr = column_extent(mask_vis)
        # per column: the line under the full curve (or mid-depth) for contrast and coupling
        r_look = np.clip(
            np.rint(np.nan_to_num(rows_all, nan=0.5 * g.height)), 0, g.height - 1
        ).astype(int)
        col_line = np.rint(g.map_line[r_look, np.arange(g.width)]).astype(int)
        col_contrast = np.where(np.isnan(rows_all), np.nan, contrast[col_line])
        col_coupled = coupled[col_line] & g.inside.any(axis=0)
        out = (rows_vis, mask_vis, gl, gr, rows_all, mask_all, col_contrast, col_coupled)
        for a in (rows_vis, mask_vis, rows_all, mask_all, col_contrast, col_coupled):
            a.setflags(write=False)
        return out


def _shadow_at(
    shadow: NDArray[np.float32], s: NDArray[np.float64], spacing: float
) -> NDArray[np.float64]:
    """Shadow factor of each line at depth ``s`` (1 where ``s`` is not finite)."""
    idx = np.clip(
        np.where(np.isfinite(s), s / spacing - 0.5, 0).astype(np.intp), 0, shadow.shape[0] - 1
    )
    return shadow[idx, np.arange(shadow.shape[1])].astype(np.float64)
