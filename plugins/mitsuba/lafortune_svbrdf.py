"""Mitsuba 3 BSDF ``lafortune_svbrdf``: a ``LafortuneSVBRDFAPI`` asset, evaluated exactly.

Usage (any vectorised RGB variant; ``llvm_ad_rgb`` needs libLLVM >= 15, e.g. Debian's
``libllvm19``)::

    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    import lafortune_svbrdf            # this file (``pipeline.exports.mitsuba.load_plugin()``)
    lafortune_svbrdf.register()
    scene = mi.load_file("shots/heldout_000.xml")   # <bsdf type="lafortune_svbrdf" ...>

Properties
    ``filename`` (string): the asset's USD file (``.usda``/``.usdc``), resolved by Mitsuba's file
    resolver (relative to the scene file). The BSDF reads what a DCC reads, the schema's
    attributes and the textures they name (:func:`pipeline.render.asset.load_asset`, the
    schema's one reader), never the fitter's arrays.

Evaluation (docs/asset.md; the same as ``pipeline.render.asset.LafortuneAsset.brdf``)
    At texture coordinate ``st`` (USD convention, (0, 0) the image's lower-left corner) the
    2 x 2 index texels around the point each contribute their own cluster's basis weights
    (read from that cluster's weight texture at that texel, not filtered) times their bilinear
    factor; ids are never filtered. A corner on an empty texel takes the cluster of the
    point's own (nearest) texel. Each (cluster, basis) is seed eq. 2 in the shading frame of
    the interpolated normal::

        f_c(u, v) = rho_d + sum_k max(0, Cxy_k (ux vx + uy vy) + Cz_k uz vz) ^ N_k

    The issue's shorthand "index nearest, weights bilinear" (the nearest texel's cluster and
    its texture filtered) would darken a one-texel line along every cluster boundary, where the
    neighbour's texels are zero in that texture; this per-corner form is the renderer's.
    ``eval`` returns ``f * max(cos theta_light, 0)`` as Mitsuba expects; like the project's
    renderer it applies no cut-off to views below the shading horizon (silhouettes).

Importance sampling
    A mixture of a cosine-weighted hemisphere (the diffuse term) and one Phong-like lobe per
    (corner, basis, lobe) of the evaluation, weighted like it: a Lafortune lobe is ``(w . u)^N`` with the axis
    ``w = (Cxy vx, Cxy vy, Cz vz)``, so it is sampled as ``cos^N`` around ``w / |w|`` with the
    channel-mean ``Cxy, Cz, N``. The mixture weights are the components' approximate albedos
    (``pi rho_d``; ``|w|^N 2 pi / (N + 1)`` per lobe). ``pdf`` is the whole mixture's density,
    so sampled and light-sampled paths combine correctly under MIS.

Why written here: Mitsuba has no Lafortune BSDF (its ``blendbsdf`` cannot carry one texture per
cluster with per-texel basis weights).
"""
from __future__ import annotations

import numpy as np

#: The BSDF's plugin name in scene files.
PLUGIN_NAME = "lafortune_svbrdf"
#: Largest exponent of exp() in single precision (exp(80) ~ 5e34 stays finite).
_LOG_CLAMP = 80.0


def register() -> None:
    """Register ``lafortune_svbrdf`` for the current Mitsuba variant (call after ``set_variant``)."""
    import mitsuba as mi

    variant = mi.variant()
    if variant is None:
        raise RuntimeError(f"{PLUGIN_NAME}: call mitsuba.set_variant() before register()")
    if variant.startswith("scalar") or "rgb" not in variant:
        raise RuntimeError(f"{PLUGIN_NAME}: needs a vectorised RGB variant (llvm_ad_rgb or cuda_ad_rgb), "
                           f"the current one is {variant}")
    cls = _bsdf_class()
    mi.register_bsdf(PLUGIN_NAME, lambda props: cls(props))


def read_asset_arrays(path: str):
    """The asset's schema data as the flat arrays the BSDF gathers from.

    Returns
    -------
    dict with ``index (h*w,) int32``, ``weights (C*h*w*B,) float32`` (cluster, row, column,
    basis), ``params (C*B*3*P,) float32`` (cluster, basis, channel, parameter), and the sizes
    ``height, width, clusters, bases, lobes``.
    """
    from pipeline.render.asset import AssetError, load_asset

    asset = load_asset(path)
    height, width = asset.index.shape
    for cluster, texture in enumerate(asset.weights):
        if texture.shape[:2] != (height, width):
            raise AssetError(f"{asset.path}: weight texture {cluster} is {texture.shape[1]}x{texture.shape[0]}, "
                             f"the index texture {width}x{height}: {PLUGIN_NAME} needs one resolution")
    index = asset.index.astype(np.int32)
    index[(index < 0) | (index >= asset.cluster_count)] = -1  # every empty id becomes -1
    return dict(index=index.ravel(), weights=np.stack(asset.weights).astype(np.float32).ravel(),
                params=asset.params.astype(np.float32).ravel(), height=height, width=width,
                clusters=asset.cluster_count, bases=asset.basis_count, lobes=asset.lobe_count)


def _bsdf_class():
    """The BSDF class of the current variant (Mitsuba types exist only once it is set)."""
    import drjit as dr
    import mitsuba as mi

    class LafortuneSVBRDF(mi.BSDF):
        """See the module docstring."""

        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            if not props.get("filename", ""):
                raise ValueError(f"{PLUGIN_NAME}: the 'filename' property (the asset's USD file) is required")
            filename = str(mi.file_resolver().resolve(props.get("filename")))
            data = read_asset_arrays(filename)
            self.filename = filename
            self.height, self.width = data["height"], data["width"]
            self.clusters, self.bases, self.lobes = data["clusters"], data["bases"], data["lobes"]
            self.param_count = 1 + 3 * self.lobes
            self.index = mi.Int32(data["index"])
            self.weights = mi.Float(data["weights"])
            self.params = mi.Float(data["params"])
            flags = mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide
            self.m_flags = flags
            self.m_components = [flags]

        # ------------------------------------------------------------------ texture lookups
        def _texel(self, row, col):
            """Flat texel index of integer (row, col), clamped to the image."""
            row = dr.clip(row, 0, self.height - 1)
            col = dr.clip(col, 0, self.width - 1)
            return mi.Int32(row) * self.width + mi.Int32(col)

        def _corners(self, uv, active):
            """The 2x2 corners: list of (cluster, flat texel, bilinear factor, valid)."""
            x = uv.x * self.width  # pipeline.conventions.st_to_texel: t = 1 is row 0
            y = (1.0 - uv.y) * self.height
            own_texel = self._texel(mi.Int32(dr.floor(y)), mi.Int32(dr.floor(x)))
            own = dr.gather(mi.Int32, self.index, own_texel, active)  # the texel containing uv
            xc, yc = x - 0.5, y - 0.5  # lattice of texel centres
            x0, y0 = dr.floor(xc), dr.floor(yc)
            fx, fy = xc - x0, yc - y0
            x0, y0 = mi.Int32(x0), mi.Int32(y0)
            corners = []
            for dy, dx, factor in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)),
                                   (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
                texel = self._texel(y0 + dy, x0 + dx)
                cluster = dr.gather(mi.Int32, self.index, texel, active)
                cluster = dr.select(cluster < 0, own, cluster)
                corners.append((cluster, texel, factor, active & (cluster >= 0)))
            return corners

        def _weight(self, cluster, texel, basis, active):
            offset = (cluster * (self.height * self.width) + texel) * self.bases + basis
            return dr.gather(mi.Float, self.weights, mi.UInt32(dr.maximum(offset, 0)), active)

        def _param(self, cluster, basis, channel, slot, active):
            offset = ((cluster * self.bases + basis) * 3 + channel) * self.param_count + slot
            return dr.gather(mi.Float, self.params, mi.UInt32(dr.maximum(offset, 0)), active)

        # ------------------------------------------------------------------ the BRDF
        def _lafortune(self, cluster, basis, u, v, active):
            """Seed eq. 2 of one (cluster, basis) per lane: a list of 3 channels."""
            planar = u.x * v.x + u.y * v.y
            normal = u.z * v.z
            channels = []
            for channel in range(3):
                value = self._param(cluster, basis, channel, 0, active)
                for lobe in range(self.lobes):
                    cxy = self._param(cluster, basis, channel, 1 + 3 * lobe, active)
                    cz = self._param(cluster, basis, channel, 2 + 3 * lobe, active)
                    exponent = self._param(cluster, basis, channel, 3 + 3 * lobe, active)
                    base = cxy * planar + cz * normal
                    power = dr.exp(dr.minimum(exponent * dr.log(dr.maximum(base, 1e-30)), _LOG_CLAMP))
                    value += dr.select(base > 0, power, 0.0)
                channels.append(value)
            return channels

        def brdf(self, corners, u, v):
            """``f (Color3f)`` at the point of ``corners`` (:meth:`_corners`) for local light ``u``
            and view ``v``."""
            total = [mi.Float(0.0), mi.Float(0.0), mi.Float(0.0)]
            for cluster, texel, factor, valid in corners:
                for basis in range(self.bases):
                    weight = self._weight(cluster, texel, basis, valid) * factor
                    valid_b = valid & (weight != 0)
                    f = self._lafortune(cluster, basis, u, v, valid_b)
                    for channel in range(3):
                        total[channel] += dr.select(valid_b, weight * f[channel], 0.0)
            return mi.Color3f(total[0], total[1], total[2])

        def _eval(self, corners, si, wo, active):
            cosine = mi.Frame3f.cos_theta(wo)
            active = mi.Bool(active) & (cosine > 0)
            value = self.brdf([(c, t, f, valid & active) for c, t, f, valid in corners], wo, si.wi) * cosine
            return dr.select(active, value, mi.Color3f(0.0))

        def eval(self, ctx, si, wo, active=True):
            return self._eval(self._corners(si.uv, active), si, wo, active)

        # ------------------------------------------------------------------ sampling
        def _mixture(self, corners, si):
            """Components of the sampling mixture: every (corner, basis, lobe) of the evaluation.

            Returns
            -------
            diffuse : Float, unnormalised weight of the cosine-hemisphere component.
            lobes : list of (weight, axis (Vector3f, unit), exponent) per (corner, basis, lobe).
            """
            v = si.wi
            diffuse = mi.Float(0.0)
            lobes = []
            for cluster, texel, factor, valid in corners:
                for basis in range(self.bases):
                    weight = dr.maximum(self._weight(cluster, texel, basis, valid) * factor, 0.0)
                    valid_b = valid & (weight > 0)
                    rho_d = sum(self._param(cluster, basis, c, 0, valid_b) for c in range(3)) / 3.0
                    diffuse += dr.select(valid_b, weight * dr.pi * dr.maximum(rho_d, 0.0), 0.0)
                    for lobe in range(self.lobes):
                        cxy, cz, exponent = (
                            sum(self._param(cluster, basis, c, slot + 3 * lobe, valid_b) for c in range(3)) / 3.0
                            for slot in (1, 2, 3))
                        exponent = dr.maximum(exponent, 1.0)
                        axis = mi.Vector3f(cxy * v.x, cxy * v.y, cz * v.z)
                        length = dr.norm(axis)
                        peak = dr.exp(dr.minimum(exponent * dr.log(dr.maximum(length, 1e-30)), _LOG_CLAMP))
                        albedo = weight * peak * (2.0 * dr.pi) / (exponent + 1.0)
                        ok = valid_b & (length > 1e-12) & dr.isfinite(albedo)
                        lobes.append((dr.select(ok, albedo, 0.0),
                                      dr.normalize(dr.select(ok, axis, mi.Vector3f(0, 0, 1))), exponent))
            return diffuse, lobes

        @staticmethod
        def _normalised(diffuse, lobes):
            """Component probabilities; all mass on the diffuse component when everything is 0."""
            total = diffuse + sum((w for w, _, _ in lobes), mi.Float(0.0))
            empty = total <= 0
            scale = dr.select(empty, 0.0, dr.rcp(dr.select(empty, 1.0, total)))
            return dr.select(empty, 1.0, diffuse * scale), [w * scale for w, _, _ in lobes]

        def _mixture_pdf(self, wo, diffuse_p, lobe_p, lobes):
            pdf = diffuse_p * dr.maximum(mi.Frame3f.cos_theta(wo), 0.0) * dr.inv_pi
            for p, (_, axis, exponent) in zip(lobe_p, lobes):
                cosine = dr.maximum(dr.dot(axis, wo), 0.0)
                lobe = (exponent + 1.0) * dr.inv_two_pi * dr.exp(
                    dr.minimum(exponent * dr.log(dr.maximum(cosine, 1e-30)), _LOG_CLAMP))
                pdf += p * dr.select(cosine > 0, lobe, 0.0)
            return pdf

        def pdf(self, ctx, si, wo, active=True):
            active = mi.Bool(active) & (mi.Frame3f.cos_theta(wo) > 0)
            diffuse, lobes = self._mixture(self._corners(si.uv, active), si)
            diffuse_p, lobe_p = self._normalised(diffuse, lobes)
            return dr.select(active, self._mixture_pdf(wo, diffuse_p, lobe_p, lobes), 0.0)

        def eval_pdf(self, ctx, si, wo, active=True):
            return self.eval(ctx, si, wo, active), self.pdf(ctx, si, wo, active)

        def sample(self, ctx, si, sample1, sample2, active=True):
            active = mi.Bool(active)
            corners = self._corners(si.uv, active)  # one lookup for the mixture and the value
            diffuse, lobes = self._mixture(corners, si)
            diffuse_p, lobe_p = self._normalised(diffuse, lobes)
            wo = mi.warp.square_to_cosine_hemisphere(sample2)
            glossy = mi.Bool(False)
            threshold = diffuse_p
            for p, (_, axis, exponent) in zip(lobe_p, lobes):
                # The lobe chosen when sample1 falls in its slice of [0, 1): cos^N around its axis.
                chosen = (sample1 >= threshold) & (sample1 < threshold + p)
                cos_alpha = dr.power(sample2.x, dr.rcp(exponent + 1.0))
                sin_alpha = dr.safe_sqrt(1.0 - cos_alpha * cos_alpha)
                phi = 2.0 * dr.pi * sample2.y
                local = mi.Vector3f(sin_alpha * dr.cos(phi), sin_alpha * dr.sin(phi), cos_alpha)
                wo = dr.select(chosen, mi.Frame3f(axis).to_world(local), wo)
                glossy = glossy | chosen
                threshold = threshold + p  # not +=: Dr.Jit adds in place, diffuse_p would change
            bs = mi.BSDFSample3f()
            bs.wo = wo
            bs.pdf = self._mixture_pdf(wo, diffuse_p, lobe_p, lobes)
            bs.eta = 1.0
            bs.sampled_component = mi.UInt32(0)
            bs.sampled_type = dr.select(glossy, mi.UInt32(+mi.BSDFFlags.GlossyReflection),
                                        mi.UInt32(+mi.BSDFFlags.DiffuseReflection))
            active &= (mi.Frame3f.cos_theta(wo) > 0) & (bs.pdf > 0)
            value = self._eval(corners, si, wo, active)
            weight = value * dr.rcp(dr.select(active, bs.pdf, 1.0))
            return bs, dr.select(active, weight, mi.Color3f(0.0))

        def traverse(self, callback):
            pass

        def parameters_changed(self, keys):
            pass

        def to_string(self):
            return (f"LafortuneSVBRDF[filename={self.filename!r}, clusters={self.clusters}, bases={self.bases}, "
                    f"lobes={self.lobes}, texels={self.width}x{self.height}]")

    return LafortuneSVBRDF
