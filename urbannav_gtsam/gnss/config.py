"""Configuration of the GNSS pseudorange/Doppler front-end (pydantic v2)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

#: System letters the front-end understands (RINEX codes).
ALLOWED_SYSTEMS = ("G", "C", "E", "R", "J")


class GnssConfig(BaseModel):
    """Settings of the GNSS front-end: satellite selection, corrections and weighting.

    Pseudorange weighting (see :func:`urbannav_gtsam.gnss.weighting.pseudorange_sigma`)::

        sigma^2 = sigma0^2 * f_el(el) * f_cn0(cn0)
        f_el(el)   = (1 + 1/sin^2(el)) / 2            ("elevation", "elevation_cn0"; 1 at zenith)
        f_cn0(cn0) = 10^((cn0_ref - cn0)/cn0_scale)    for cn0 < cn0_ref, else 1
                                                        ("cn0", "elevation_cn0"; NaN C/N0 -> 1)
    """

    model_config = ConfigDict(extra="forbid")

    systems: list[str] = Field(
        default_factory=lambda: ["G", "C", "E", "R"],
        description="GNSS systems to use, RINEX letters among G (GPS), C (BeiDou), E (Galileo), "
        "R (GLONASS), J (QZSS).",
    )
    elevation_mask_deg: float = Field(
        15.0, ge=-90.0, le=90.0, description="Elevation mask [deg]; satellites below are dropped."
    )
    min_cn0_dbhz: float = Field(
        0.0, description="Minimum carrier-to-noise density [dB-Hz]; NaN C/N0 always passes."
    )
    weighting: Literal["constant", "elevation", "cn0", "elevation_cn0"] = Field(
        "elevation_cn0", description="Pseudorange sigma model (see class docstring)."
    )
    sigma0_m: float = Field(
        3.0, gt=0.0, description="Reference pseudorange 1-sigma [m]: zenith, C/N0 >= cn0_ref."
    )
    cn0_ref_dbhz: float = Field(
        45.0, description="C/N0 [dB-Hz] at and above which the sigma is not inflated."
    )
    cn0_scale_db: float = Field(
        10.0,
        gt=0.0,
        description="C/N0 scale [dB]: below cn0_ref, sigma^2 is multiplied by "
        "10^((cn0_ref - cn0)/cn0_scale_db) (variance x10 per cn0_scale_db dB below cn0_ref).",
    )
    iono: Literal["klobuchar", "none"] = Field(
        "klobuchar",
        description="Ionosphere model: broadcast GPS Klobuchar scaled to each frequency.",
    )
    tropo: Literal["saastamoinen", "none"] = Field(
        "saastamoinen",
        description="Troposphere model: Saastamoinen, standard atmosphere, 70% humidity.",
    )
    use_doppler: bool = Field(
        True, description="Pass Doppler [Hz] to the estimator (else all NaN)."
    )
    doppler_sigma_mps: float = Field(
        0.5, gt=0.0, description="1-sigma of the Doppler range rate (-lambda*D) [m/s]."
    )
    clock_tag_grid_s: float = Field(
        1.0,
        gt=0.0,
        description="Grid [s] of nominal epoch times: clock_tag_offset_s = tow - round(tow/grid)*grid. "
        "Use the nominal observation interval (1.0 s at 1 Hz): a 0.01 s grid misassigns tags more "
        "than 5 ms off the second (the TST u-blox data has x.993 tags, i.e. -7 ms).",
    )
    min_satellites: int = Field(
        4, ge=1, description="Minimum satellites after all masks; fewer -> the epoch is skipped."
    )

    min_satellites_tracking: int = Field(
        1,
        ge=1,
        description="Once an estimator runs (EKF, factor graph), an epoch with at least this many "
        "satellites still adds them; the motion model carries the rest.",
    )

    @field_validator("systems")
    @classmethod
    def _check_systems(cls, value: list[str]) -> list[str]:
        out: list[str] = []
        for s in value:
            s = s.strip().upper()
            if s not in ALLOWED_SYSTEMS:
                raise ValueError(
                    f"unknown GNSS system {s!r}; allowed: {', '.join(ALLOWED_SYSTEMS)}"
                )
            if s not in out:
                out.append(s)
        if not out:
            raise ValueError("systems must not be empty")
        return out
