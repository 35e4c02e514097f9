"""Figs. 5-7 of Sijacki & Springel (2006), sec. 5: the four AGN-cluster runs (issue 24), from their snapshots.

    python docs/agn_figures.py --run                  # run the four presets (20000 gas particles each), then plot
    python docs/agn_figures.py --run --n-gas 50000    # larger
    python docs/agn_figures.py --runs out/agn         # plot runs already made (out/agn/<preset>/)

The runs are the presets ``agn_cluster_cooling``, ``_bubbles``, ``_f03`` and ``_f1`` (jaxsph/problems.py), each
to 0.15 t_H; ``--run`` makes them with ``python -m jaxsph run <preset> --out <runs>/<preset>``.  Writes
``fig5_profiles.png``, ``fig6_temperature_maps.png`` and ``fig7_unsharp_xray.png`` into ``--out`` (default
docs/figures/) and prints the numbers docs/validation.md quotes (also written to ``agn_numbers.md`` there).

Fig. 5: radial profiles of gas density, mass-weighted temperature and entropy at 0.15 t_H, the four runs and the
        initial state.
Fig. 6: mass-weighted temperature maps of the central region (a slab of +-150 h^-1 kpc about the centre,
        viewed across the bubble axis) with the projected velocity field, f = 0.3 (top) and f = 1 (bottom).
Fig. 7: unsharp-masked X-ray maps (the map minus itself smoothed with a Gaussian of 50 h^-1 kpc) and the
        projected sound-wave energy density of SS06 eq. 35 (rho_0 the smoothed column, rho' = column - rho_0),
        f = 0.3 (left) and f = 1 (right), with the total sound energy.

Bubble tracking (``jaxsph.analysis.bubble_extent`` / ``bubble_survives``): a bubble k survives while at least
half of the gas it heated (``BubbleTag`` = k + 1) has an entropy A above 1.5x the median A of the gas no bubble
heated at the same radius (shells 10 % wide): it is still a distinct hot structure, not mixed into its
surroundings.  Its age is t - t_k.  The functions take run folders, so that notebooks/agn_bubbles.ipynb uses
them at small size.
"""
from __future__ import annotations

import argparse
import pathlib
import subprocess
import sys

import jax
import matplotlib

jax.config.update("jax_enable_x64", True)   # (luminosities of 1e40 erg/s and more overflow float32)
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxsph import analysis, io  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent
PRESETS = {"agn_cluster_cooling": ("cooling + star formation, AV", "tab:blue", "-"),
           "agn_cluster_bubbles": ("+ bubbles, AV", "tab:green", ":"),
           "agn_cluster_f03": ("+ bubbles, Braginskii f = 0.3", "tab:red", "--"),
           "agn_cluster_f1": ("+ bubbles, Braginskii f = 1", "tab:orange", "-.")}
H = 0.7                     # the presets' h: lengths in h^-1 kpc are code kpc x h
K_B_KEV = 8.617333262e-8    # keV / K
M_P = 1.67262192595e-24     # g
ERG_PER_CODE = 1.98841e43 * 1e10   # 1e10 solMass (km/s)^2 in erg
GAMMA = 5.0 / 3.0
X_H = 0.76


def run_presets(runs: pathlib.Path, n_gas: int, extra=()) -> None:
    """``python -m jaxsph run`` each preset into ``runs/<preset>`` (``extra``: more command-line options)."""
    for name in PRESETS:
        cmd = [sys.executable, "-m", "jaxsph", "run", name, "--out", str(runs / name), "--quiet",
               "--set", f"initial_conditions.params.n_gas={n_gas}", *extra]
        print(" ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)


def snapshots(folder) -> list[dict]:
    """The snapshots of a run folder in time order (``io.read_snapshot``)."""
    return [io.read_snapshot(p) for p in sorted(pathlib.Path(folder).glob("snapshot_*.hdf5"))]


def centre_of(snap: dict) -> np.ndarray:
    """The cluster centre: the NFW halo's (the box centre in the presets)."""
    return np.full(3, 0.5 * float(snap["Header"]["BoxSize"]))


def _gas(snap: dict):
    """The live gas of a snapshot (mass > 0, no boundary)."""
    keep = (snap["Masses"] > 0) & (snap["BoundaryFlag"] == 0)
    return {k: v[keep] for k, v in snap.items() if isinstance(v, np.ndarray) and len(v) == len(keep)}


def profiles(snap: dict, edges_hkpc) -> dict:
    """Density [g/cm^3], mass-weighted T [K] and entropy k_B T / n_e^(2/3) [keV cm^2] in shells of
    ``edges_hkpc`` [h^-1 kpc] (``analysis.cluster_profiles`` with each particle's T and n_e / n_H)."""
    g, hdr = _gas(snap), snap["Header"]
    rho_cgs = g["Density"] * hdr["UnitMass_in_g"] / hdr["UnitLength_in_cm"] ** 3
    edges = np.asarray(edges_hkpc) / H
    p = analysis.cluster_profiles(g["Coordinates"], g["Masses"], rho_cgs, g["InternalEnergy"], centre_of(snap),
                                  edges, temperature=g["Temperature"], electron_fraction=g["ElectronAbundance"],
                                  hydrogen_fraction=X_H)
    unit_rho = hdr["UnitMass_in_g"] / hdr["UnitLength_in_cm"] ** 3
    return dict(r=np.asarray(p["r"]) * H, density=np.asarray(p["density"]) * unit_rho,
                temperature=np.asarray(p["temperature"]), entropy=np.asarray(p["entropy"]) * K_B_KEV,
                mass=np.asarray(p["mass"]))


def stellar_mass(folder) -> float:
    """Stars formed by the end of a run [code mass], from statistics.csv."""
    rows = np.genfromtxt(pathlib.Path(folder) / "statistics.csv", delimiter=",", names=True)
    return float(np.atleast_1d(rows["M_stars"])[-1])


def _slab(snap: dict, half_hkpc: float, half_width_hkpc: float, axis: int = 0):
    """The gas of a slab |x_axis - c| < ``half_hkpc`` whose kernels reach the square of half-width
    ``half_width_hkpc`` about the centre in the two other axes (the others contribute nothing to a map of it)."""
    g = _gas(snap)
    c = centre_of(snap)
    x, h = g["Coordinates"], g["SmoothingLength"]
    sel = np.abs(x[:, axis] - c[axis]) < half_hkpc / H
    for d in range(3):
        if d != axis:
            sel &= np.abs(x[:, d] - c[d]) < half_width_hkpc / H + h
    return {k: v[sel] for k, v in g.items()}, c


def temperature_map(snap: dict, half_width_hkpc=400.0, npix=160, slab_hkpc=150.0, arrows=16):
    """Mass-weighted T [K] map across the bubble axis (x projected out; y horizontal, z vertical) and the
    mass-weighted projected velocity (v_y, v_z) [km/s] on an ``arrows`` x ``arrows`` grid."""
    g, c = _slab(snap, slab_hkpc, half_width_hkpc)
    w = half_width_hkpc / H
    ext = (c[1] - w, c[1] + w, c[2] - w, c[2] + w)
    pix = 2 * w / npix
    st = analysis.stencil_for(g["SmoothingLength"], pix)
    tmap = analysis.weighted_map(g["Coordinates"], g["SmoothingLength"], g["Masses"], g["Temperature"], ext, npix,
                                 axis=0, stencil=st)
    sta = analysis.stencil_for(g["SmoothingLength"], 2 * w / arrows)
    vy, vz = (analysis.weighted_map(g["Coordinates"], g["SmoothingLength"], g["Masses"], g["Velocities"][:, k],
                                    ext, arrows, axis=0, stencil=sta) for k in (1, 2))
    return np.asarray(tmap), np.asarray(vy), np.asarray(vz), ext


def xray_and_sound(snap: dict, half_width_hkpc=400.0, npix=128, smooth_hkpc=50.0, slab_hkpc=1000.0):
    """The X-ray map [erg/s per pixel] (KWH96 cooling luminosity of each particle, ``analysis.xray_luminosity``)
    of the gas within ``slab_hkpc`` of the centre along the line of sight, its unsharp-masked version (minus a
    Gaussian smoothing on ``smooth_hkpc``), the sound-energy map of eq. 35 [erg per pixel] and its total [erg]
    over the map, and the map's extent.  The maps are made 3 smoothing lengths wider on every side and cropped,
    so that the smoothing near the edges sees the gas beyond them (the X-ray surface brightness falls steeply
    outwards: smoothed over the map's own pixels alone, it leaves a rim at the edges)."""
    from jaxsph import cooling

    margin = int(np.ceil(3 * smooth_hkpc / (2 * half_width_hkpc / npix)))
    big = npix + 2 * margin
    half_big = half_width_hkpc * big / npix
    g, c = _slab(snap, slab_hkpc, half_big)
    hdr = snap["Header"]
    w = half_big / H
    ext = (c[1] - w, c[1] + w, c[2] - w, c[2] + w)
    pix = 2 * w / big
    st = analysis.stencil_for(g["SmoothingLength"], pix)
    y = (1 - X_H) / (4 * X_H)
    lam = cooling.cooling_function(g["Temperature"], y, xp=np) * cooling.LAMBDA_UNIT
    nh_per_rho = X_H * hdr["UnitMass_in_g"] / hdr["UnitLength_in_cm"] ** 3 / M_P
    lum = analysis.xray_luminosity(g["Masses"], g["Density"], lam, nh_per_rho, hdr["UnitLength_in_cm"] ** 3)
    xmap = np.asarray(analysis.project(g["Coordinates"], g["SmoothingLength"], lum, ext, big, axis=0, stencil=st))
    sharp = np.asarray(analysis.unsharp_mask(xmap, pix, smooth_hkpc / H, normalise=True))
    col = analysis.project(g["Coordinates"], g["SmoothingLength"], g["Masses"], ext, big, axis=0, stencil=st)
    cs2 = GAMMA * (GAMMA - 1) * g["InternalEnergy"]
    cs2_col = analysis.weighted_map(g["Coordinates"], g["SmoothingLength"], g["Masses"], cs2, ext, big, axis=0,
                                    stencil=st)
    es, _ = analysis.sound_wave_energy(col, np.nan_to_num(np.asarray(cs2_col)), pix, smooth_hkpc / H)
    crop = (slice(margin, margin + npix), slice(margin, margin + npix))
    es = np.asarray(es)[crop] * pix * pix * ERG_PER_CODE
    w = half_width_hkpc / H
    return xmap[crop], sharp[crop], es, float(es.sum()), (c[1] - w, c[1] + w, c[2] - w, c[2] + w)


def bubbles(folder, first_gyr: float = 0.1, interval_gyr: float = 0.1, contrast: float = 1.5) -> list[dict]:
    """Per bubble with tagged gas in the run's last snapshot: its number, age [Myr], the largest distance of its
    gas from the centre [h^-1 kpc] and whether it survives (module docstring).  Event k was at first + k
    interval (the presets: 1e8 yr apart, the first at 1e8 yr)."""
    snaps = snapshots(folder)
    last = _gas(snaps[-1])
    c = centre_of(snaps[0])
    if "BubbleTag" not in last:
        return []
    r = np.linalg.norm(last["Coordinates"] - c, axis=1)
    # the surroundings: the median A of the gas no bubble heated, in shells of 10 % in radius, at each particle
    calm = last["BubbleTag"] == 0
    edges = np.geomspace(max(r.min(), 1e-3), r.max() * 1.001, int(np.log(r.max() / max(r.min(), 1e-3)) / 0.1) + 2)
    shell = np.clip(np.searchsorted(edges, r) - 1, 0, len(edges) - 2)
    med = np.array([np.median(last["Entropy"][calm & (shell == k)]) if np.any(calm & (shell == k)) else np.nan
                    for k in range(len(edges) - 1)])
    background = med[shell]
    t_gyr = float(snaps[-1]["Header"]["Time"]) * 0.97779
    out = []
    for tag in sorted(set(np.unique(last["BubbleTag"])) - {0}):
        kk = int(tag) - 1
        ext, n = analysis.bubble_extent(last["Coordinates"], last["BubbleTag"], kk, c)
        alive = analysis.bubble_survives(last["Entropy"], last["BubbleTag"], kk, background, contrast=contrast)
        out.append(dict(bubble=kk + 1, age_myr=1e3 * (t_gyr - (first_gyr + kk * interval_gyr)),
                        particles=int(n), extent_hkpc=float(ext) * H, survives=bool(alive)))
    return out


def fig5_profiles(runs: pathlib.Path):
    """Fig. 5 and its numbers: per run the profiles at its last snapshot; the initial state dashed grey."""
    edges = np.logspace(np.log10(15.0), np.log10(2000.0), 20)
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2))
    numbers = {}
    init = init_centre = None
    for name, (label, colour, style) in PRESETS.items():
        snaps = snapshots(runs / name)
        if not snaps:
            continue
        p = profiles(snaps[-1], edges)
        if init is None:
            init = profiles(snaps[0], edges)
            init_centre = profiles(snaps[0], [0.0, 30.0])
            for ax, key in zip(axes, ("density", "temperature", "entropy")):
                ax.plot(init["r"], init[key], color="0.6", lw=1, ls="--", label="initial")
        for ax, key in zip(axes, ("density", "temperature", "entropy")):
            ax.plot(p["r"], p[key], color=colour, ls=style, lw=1.6, label=label)
        numbers[name] = dict(profile=p, stars=stellar_mass(runs / name), time=float(snaps[-1]["Header"]["Time"]),
                             centre=profiles(snaps[-1], [0.0, 30.0]))
    for ax, ylabel in zip(axes, (r"$\rho$ [g cm$^{-3}$]", r"$T_{\rm mw}$ [K]", r"$S$ [keV cm$^2$]")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(r"$r$ [$h^{-1}$ kpc]")
        ax.set_ylabel(ylabel)
    axes[0].legend(fontsize=7)
    fig.suptitle(r"SS06 Fig. 5: the isolated $10^{15} h^{-1} M_\odot$ cluster at $t = 0.15\,t_H$")
    fig.tight_layout()
    numbers["initial"] = dict(profile=init, centre=init_centre, stars=0.0)
    return fig, numbers


def fig6_temperature_maps(runs: pathlib.Path, npix=160):
    """Fig. 6: f = 0.3 (top), f = 1 (bottom)."""
    fig, axes = plt.subplots(2, 1, figsize=(5.6, 10))
    for ax, name in zip(axes, ("agn_cluster_f03", "agn_cluster_f1")):
        snaps = snapshots(runs / name)
        if not snaps:
            continue
        tmap, vy, vz, ext = temperature_map(snaps[-1], npix=npix)
        c = centre_of(snaps[-1])
        e = [(v - c[1 + i // 2]) * H for i, v in enumerate(ext)]
        im = ax.imshow(np.log10(tmap.T), origin="lower", extent=e, cmap="inferno")
        n = vy.shape[0]
        cell = (e[1] - e[0]) / n
        g = e[0] + (np.arange(n) + 0.5) * cell
        vmax = float(np.nanmax(np.hypot(vy, vz)))
        # the fastest arrow one cell long
        ax.quiver(g, g, np.nan_to_num(vy.T), np.nan_to_num(vz.T), color="white", angles="xy", scale_units="xy",
                  scale=vmax / cell, width=0.004)
        ax.set_title(f"{PRESETS[name][0]}, t = {float(snaps[-1]['Header']['Time']) * 0.97779:.2f} Gyr; "
                     f"longest arrow {vmax:.0f} km/s", fontsize=9)
        ax.set_xlabel(r"$y$ [$h^{-1}$ kpc]")
        ax.set_ylabel(r"$z$ [$h^{-1}$ kpc]")
        fig.colorbar(im, ax=ax, label=r"log$_{10}\,T_{\rm mw}$ [K]")
    fig.tight_layout()
    return fig


def fig7_unsharp_xray(runs: pathlib.Path, npix=128):
    """Fig. 7: unsharp-masked X-ray maps (top) and the sound-energy maps of eq. 35 (bottom), f = 0.3 and 1;
    returns the figure and the total sound energies [erg]."""
    fig, axes = plt.subplots(2, 2, figsize=(10, 9))
    totals = {}
    for col, name in enumerate(("agn_cluster_f03", "agn_cluster_f1")):
        snaps = snapshots(runs / name)
        if not snaps:
            continue
        xmap, sharp, es, total, ext = xray_and_sound(snaps[-1], npix=npix)
        totals[name] = total
        c = centre_of(snaps[-1])
        e = [(v - c[1 + i // 2]) * H for i, v in enumerate(ext)]
        # shown as the residual relative to the smoothed map, (I - I_s) / I_s: the emission falls by orders of
        # magnitude from the centre, and the absolute residual is the central peak alone
        rel = sharp / np.where(xmap - sharp > 0, xmap - sharp, np.inf)
        lim = np.percentile(np.abs(rel), 99)
        axes[0, col].imshow(rel.T, origin="lower", extent=e, cmap="RdBu_r", vmin=-lim, vmax=lim)
        axes[0, col].set_title(f"unsharp X-ray (I - I_50) / I_50, {PRESETS[name][0]}", fontsize=9)
        im = axes[1, col].imshow(np.log10(np.maximum(es.T, es.max() * 1e-4)), origin="lower", extent=e,
                                 cmap="viridis")
        axes[1, col].set_title(f"sound energy (eq. 35): total {total:.2g} erg", fontsize=9)
        fig.colorbar(im, ax=axes[1, col], label="log$_{10}$ erg per pixel")
        for ax in axes[:, col]:
            ax.set_xlabel(r"$y$ [$h^{-1}$ kpc]")
            ax.set_ylabel(r"$z$ [$h^{-1}$ kpc]")
    fig.tight_layout()
    return fig, totals


def heating_radius(p_bubbles: dict, p_cooling: dict, excess: float = 0.1) -> float:
    """The outer edge [h^-1 kpc] of the run of shells, from the innermost one with gas in both runs, in which
    the bubble run's entropy exceeds the cooling run's by more than ``excess`` (0 if not even the first)."""
    ratio = p_bubbles["entropy"] / p_cooling["entropy"]
    ok = np.isfinite(ratio)
    first = int(np.argmax(ok))
    above = ok[first:] & (ratio[first:] > 1 + excess)
    n = len(above) if above.all() else int(np.argmin(above))
    return float(p_bubbles["r"][first + n - 1]) if n > 0 else 0.0


def numbers_table(prof: dict, bub: dict, sound: dict) -> str:
    """The markdown table of the measured numbers (docs/validation.md)."""
    lines = ["| run | stars formed [1e10 Msun] | rho(< 30 h^-1 kpc) [g/cm^3] | T_mw(< 30) [K] | S(< 30) [keV cm^2] | "
             "heated to (S > 1.1 x run 1) [h^-1 kpc] | bubbles alive / tagged | oldest alive [Myr] | farthest "
             "alive [h^-1 kpc] | sound energy [erg] |", "|" + " --- |" * 10]
    cool = prof.get("agn_cluster_cooling", {}).get("profile")
    for name in ("initial", *PRESETS):
        if name not in prof or prof[name]["profile"] is None:
            continue
        p = prof[name]["centre"]
        i = 0
        hr = (heating_radius(prof[name]["profile"], cool)
              if cool is not None and name not in ("agn_cluster_cooling", "initial") else float("nan"))
        b = bub.get(name, [])
        alive = [x for x in b if x["survives"]]
        lines.append(f"| {name} | {prof[name]['stars']:.3g} | {p['density'][i]:.3g} | {p['temperature'][i]:.3g} | "
                     f"{p['entropy'][i]:.3g} | {hr:.0f} | {len(alive)} / {len(b)} | "
                     f"{max((x['age_myr'] for x in alive), default=float('nan')):.0f} | "
                     f"{max((x['extent_hkpc'] for x in alive), default=float('nan')):.0f} | "
                     f"{sound.get(name, float('nan')):.3g} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default=str(ROOT / "out" / "agn"), help="folder holding <preset>/ run folders")
    ap.add_argument("--run", action="store_true", help="make the four runs first")
    ap.add_argument("--n-gas", type=int, default=20000)
    ap.add_argument("--out", default=str(ROOT / "docs" / "figures"))
    args = ap.parse_args(argv)
    runs, out = pathlib.Path(args.runs), pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.run:
        run_presets(runs, args.n_gas)
    fig5, prof = fig5_profiles(runs)
    fig5.savefig(out / "fig5_profiles.png", dpi=110)
    fig6_temperature_maps(runs).savefig(out / "fig6_temperature_maps.png", dpi=110)
    fig7, sound = fig7_unsharp_xray(runs)
    fig7.savefig(out / "fig7_unsharp_xray.png", dpi=110)
    for name in ("agn_cluster_cooling", "agn_cluster_bubbles"):   # (the method's floor: no or AV-damped waves)
        snaps = snapshots(runs / name) if (runs / name).exists() else []
        if snaps:
            sound[name] = xray_and_sound(snaps[-1])[3]
    bub = {name: bubbles(runs / name) for name in PRESETS if (runs / name).exists()}
    table = numbers_table(prof, bub, sound)
    for name, b in bub.items():
        if b:
            print(name, "bubbles:", ", ".join(f"#{x['bubble']} {x['age_myr']:.0f} Myr {x['extent_hkpc']:.0f} "
                                              f"h^-1 kpc {'alive' if x['survives'] else 'mixed'}" for x in b))
    print(table)
    (out / "agn_numbers.md").write_text(table + "\n")
    print(f"figures in {out}")


if __name__ == "__main__":
    main()
