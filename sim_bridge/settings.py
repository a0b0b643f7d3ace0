"""Simulator settings: validated, frozen, from ``configs/sim_bridge.yaml`` and the command line."""
from __future__ import annotations

from typing import Literal

from pydantic import Field

from companion.base.config import FiniteFloat, PosFloat, Frozen
from sim_bridge.params import PARAM_DEFS
from sim_bridge.streams import STREAMS



class LinkConfig(Frozen):
    url: str = Field(description="pymavlink connection string")
    bind_port: int | None = Field(None, ge=0, le=65535, description="local UDP port for udpout:")
    profile: Literal["onboard", "normal"] = "onboard"


class HomeConfig(Frozen):
    lat_deg: FiniteFloat = Field(47.397742, ge=-90, le=90)
    lon_deg: FiniteFloat = Field(8.545594, ge=-180, le=180)
    alt_m: FiniteFloat = 488.0


class SecurityConfig(Frozen):
    """MAVLink 2 signing (key from a file or an environment variable, never in this file) and a
    sender allowlist for every link."""

    signing_key_file: str | None = Field(None, description="key file: 64 hex digits or 32 raw bytes, mode 0600")
    signing_key_env: str | None = Field(None, description="environment variable holding the key (hex)")
    allow_insecure_key_file: bool = False
    allow: list[str] = Field([], description="senders listened to, SYS:COMP (* = any); empty = all")

    def model_post_init(self, _ctx) -> None:
        from companion.base.security import Allowlist

        if self.signing_key_file and self.signing_key_env:
            raise ValueError("security: give signing_key_file or signing_key_env, not both")
        Allowlist.parse(self.allow)


class SimBridgeConfig(Frozen):
    clock: Literal["lockstep", "realtime"] = "lockstep"
    dt_s: PosFloat = Field(0.01, le=0.1)
    lockstep_fallback_s: PosFloat = Field(0.05, le=5.0, description="wall time without setpoints before "
                                          "the lockstep clock falls back to real time")
    seed: int | None = None
    vehicle: str = "hexacopter.yaml"
    scenario: str | None = None
    # what flies (sim_bridge.plants): paper, matched, realistic or a preset file; None: the
    # scenario's plant.preset (paper without a scenario)
    plant: str | None = None
    onboard: LinkConfig = LinkConfig(url="udpout:127.0.0.1:14540", bind_port=14580)
    gcs: LinkConfig | None = LinkConfig(url="udpout:127.0.0.1:14550", bind_port=18570, profile="normal")
    extra_links: list[LinkConfig] = []
    params: dict[str, float] = {}
    stream_rates_hz: dict[str, float] = {}
    home: HomeConfig = HomeConfig()
    security: SecurityConfig = SecurityConfig()

    def model_post_init(self, _ctx) -> None:
        names = {d.name for d in PARAM_DEFS}
        for k in self.params:
            if k not in names:
                raise ValueError(f"params: unknown parameter {k!r} (have {sorted(names)})")
        for k in self.stream_rates_hz:
            if k not in STREAMS:
                raise ValueError(f"stream_rates_hz: unknown stream {k!r} (have {sorted(STREAMS)})")


