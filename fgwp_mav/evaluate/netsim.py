"""One ns-3 run: a placed flying network carrying each FAP's demand to the FGW.

The network of the paper's evaluation, built with the ``ns3`` PyPI wheel (3.44, cppyy bindings):
802.11ac ad hoc, one spatial stream, 800 ns guard interval, the channel of the scenario's MCS
table (channel 50, 160 MHz for ``vht160``), free-space (Friis) loss at the scenario's carrier,
``IdealWifiManager``, the same TX power on every node, ARP caches filled before the start, and a
UDP flow with Poisson arrivals from every FAP to the FGW at the FAP's demand. FlowMonitor gives
each flow's delivered packets and delay. Seed and run go to ns-3's RngSeedManager (the paper:
seed 20, runs 1..20).

The receiver noise is set so that ns-3's thermal noise (kTB times the noise figure) equals the
scenario's ``noise_dbm``; with it, ns-3's link budget is the placement core's (a test checks
``FriisPropagationLossModel`` against ``radio.free_space_path_loss_db``).

ns-3's simulator is one global per process, so runs in a process are serialised by a lock. The
wheel is imported on first use (about 8 s, 700 MB) from an empty temporary folder, because it
looks for an ns-3 build in the working directory; the two "Failed to materialize symbols" lines
cling prints while loading are dropped, anything else it prints is passed on.

Inputs and outputs are plain dataclasses of floats, so a run pickles cheaply to a process pool
or a Dask worker.
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ..scenario import Radio

BOLTZMANN_J_PER_K = 1.380649e-23
NS3_NOISE_TEMPERATURE_K = 290.0

# MCS table -> (802.11ac channel number, width MHz, centre frequency Hz)
CHANNELS: dict[str, tuple[int, int, float]] = {
    "vht160": (50, 160, 5250e6),
    "vht80": (42, 80, 5210e6),
    "vht40": (38, 40, 5190e6),
    "vht20": (36, 20, 5180e6),
}

_PORT = 9
_lock = threading.Lock()
_ns = None  # the imported ``ns`` namespace, once loaded


@dataclass(frozen=True)
class NetworkSetup:
    """What the ns-3 network is, besides where the nodes are."""

    mcs_table: str = "vht160"
    frequency_hz: float = 5250e6
    noise_dbm: float = -85.0
    packet_size_bytes: int = 1400
    start_s: float = 1.0
    duration_s: float = 5.0
    drain_s: float = 0.5
    rng_seed: int = 20
    # dB the receivers lose beyond ns-3's ideal AWGN decoder, added to the noise figure. ns-3's
    # IdealWifiManager decodes each MCS 7-13 dB below the minimum SNRs of the MCS table the
    # placement uses (measured: README, "Network evaluation"); about 10 dB lines the two up.
    implementation_loss_db: float = 0.0

    def __post_init__(self) -> None:
        if self.mcs_table not in CHANNELS:
            raise ValueError(
                f"mcs_table {self.mcs_table!r}: ns-3 channel unknown; known: {', '.join(CHANNELS)}"
            )
        if self.packet_size_bytes < 12 or self.packet_size_bytes > 65507:
            raise ValueError(
                f"packet_size_bytes {self.packet_size_bytes}: must be 12..65507 (UDP payload)"
            )
        if not self.duration_s > 0 or self.start_s < 0 or self.drain_s < 0:
            raise ValueError("duration_s must be > 0 and start_s, drain_s >= 0")
        if not 0 <= self.implementation_loss_db <= 40:
            raise ValueError(
                f"implementation_loss_db {self.implementation_loss_db}: must be 0..40 dB"
            )

    def with_radio(self, radio: Radio) -> NetworkSetup:
        """This setup on the scenario's radio model, as is: its MCS table, frequency and noise
        floor."""
        return replace(
            self,
            mcs_table=radio.mcs_table,
            frequency_hz=radio.frequency_hz,
            noise_dbm=radio.noise_dbm,
        )

    @property
    def width_mhz(self) -> int:
        return CHANNELS[self.mcs_table][1]

    def noise_figure_db(self) -> float:
        """The receiver noise figure that makes ns-3's noise floor ``noise_dbm`` (+ implementation
        loss)."""
        ktb_dbm = 10.0 * math.log10(
            BOLTZMANN_J_PER_K * NS3_NOISE_TEMPERATURE_K * self.width_mhz * 1e6 * 1e3
        )
        return self.noise_dbm - ktb_dbm + self.implementation_loss_db


@dataclass(frozen=True)
class RunSpec:
    """One simulation: FAPs with demands, the FGW, one TX power for all, one RngRun."""

    fap_ids: tuple[str, ...]
    fap_positions_m: tuple[tuple[float, float, float], ...]
    demand_bps: tuple[float, ...]
    fgw_position_m: tuple[float, float, float]
    tx_power_dbm: float
    rng_run: int
    setup: NetworkSetup = field(default_factory=NetworkSetup)
    # several FGWs, each a sink: the ones after the first, and the FGW each FAP sends to
    # (0 is fgw_position_m, k >= 1 is more_fgw_positions_m[k - 1]); empty: one FGW
    more_fgw_positions_m: tuple[tuple[float, float, float], ...] = ()
    fap_gateway: tuple[int, ...] = ()


@dataclass(frozen=True)
class FlowResult:
    fap_id: str
    demand_bps: float
    tx_packets: int
    rx_packets: int
    throughput_bps: float  # UDP payload received / max(traffic time, first sent .. last received)
    mean_delay_s: float  # nan when nothing arrived

    @property
    def delivered_ratio(self) -> float:
        return self.throughput_bps / self.demand_bps if self.demand_bps > 0 else float("nan")


@dataclass(frozen=True)
class RunResult:
    flows: tuple[FlowResult, ...]
    offered_bps: float
    throughput_bps: float  # aggregate at the FGW
    mean_delay_s: float  # over every packet received at the FGW
    events_wall_s: float  # wall time of this run (build + simulate)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> RunResult:
        return cls(**{**d, "flows": tuple(FlowResult(**f) for f in d["flows"])})


_CPP_FLOWS = r"""
#include "ns3/core-module.h"
#include "ns3/network-module.h"
#include "ns3/internet-module.h"
namespace fgwp_eval {
// UDP packets of a fixed size with exponential gaps (Poisson arrivals), all in C++ so the event
// loop never calls back into Python.
struct PoissonFlow {
  ns3::Ptr<ns3::Socket> socket;
  ns3::Ptr<ns3::ExponentialRandomVariable> gap;
  uint32_t size;
  ns3::Time stop;
  void Send() {
    socket->Send(ns3::Create<ns3::Packet>(size));
    ns3::Time next = ns3::Seconds(gap->GetValue());
    if (ns3::Simulator::Now() + next < stop)
      ns3::Simulator::Schedule(next, &PoissonFlow::Send, this);
  }
};
static std::vector<std::unique_ptr<PoissonFlow>> g_flows;
void StartPoissonFlow(ns3::Ptr<ns3::Node> src, ns3::Ipv4Address dst, uint16_t port, double rate_bps,
                      uint32_t size, double start_s, double stop_s, int64_t stream) {
  auto f = std::make_unique<PoissonFlow>();
  f->socket = ns3::Socket::CreateSocket(src, ns3::UdpSocketFactory::GetTypeId());
  f->socket->Connect(ns3::InetSocketAddress(dst, port));
  f->gap = ns3::CreateObject<ns3::ExponentialRandomVariable>();
  f->gap->SetAttribute("Mean", ns3::DoubleValue(size * 8.0 / rate_bps));
  f->gap->SetStream(stream);
  f->size = size;
  f->stop = ns3::Seconds(stop_s);
  ns3::Simulator::Schedule(ns3::Seconds(start_s + f->gap->GetValue()), &PoissonFlow::Send, f.get());
  g_flows.push_back(std::move(f));
}
void ClearFlows() { g_flows.clear(); }
}
"""

_CLING_NOISE = ("Failed to materialize symbols",)


def _import_ns3():
    """Import the wheel once per process, from an empty folder, with cling's load noise dropped."""
    global _ns
    if _ns is not None:
        return _ns
    cwd = os.getcwd()
    saved_fd = os.dup(2)
    with tempfile.TemporaryDirectory(prefix="fgwp-ns3-") as empty, tempfile.TemporaryFile() as err:
        try:
            sys.stderr.flush()
            os.dup2(err.fileno(), 2)
            os.chdir(empty)
            try:
                import cppyy  # type: ignore[import-not-found,import-untyped]
                from ns import ns  # type: ignore[import-not-found,import-untyped]
            except ImportError as e:
                raise ImportError(
                    f"ns-3 is not installed ({e}); install the evaluate extra: pip install "
                    "'fgwp-mav[evaluate]'"
                ) from None
            cppyy.cppdef(_CPP_FLOWS)
        finally:
            os.chdir(cwd)
            os.dup2(saved_fd, 2)
            os.close(saved_fd)
        err.seek(0)
        for line in err.read().decode(errors="replace").splitlines():
            if line.strip() and not any(s in line for s in _CLING_NOISE):
                print(line, file=sys.stderr)
    _ns = ns
    return ns


def ns3_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ns3")
    except PackageNotFoundError:
        return "not installed"


def friis_rx_power_dbm(tx_power_dbm: float, distance_m: float, frequency_hz: float) -> float:
    """ns-3's own FriisPropagationLossModel between two nodes ``distance_m`` apart (for oracles)."""
    with _lock:
        ns = _import_ns3()
        model = ns.CreateObject["FriisPropagationLossModel"]()
        model.SetAttribute("Frequency", ns.DoubleValue(frequency_hz))
        a = ns.CreateObject["ConstantPositionMobilityModel"]()
        b = ns.CreateObject["ConstantPositionMobilityModel"]()
        a.SetPosition(ns.Vector(0.0, 0.0, 0.0))
        b.SetPosition(ns.Vector(distance_m, 0.0, 0.0))
        return float(model.CalcRxPower(tx_power_dbm, a, b))


def simulate(spec: RunSpec) -> RunResult:
    """Build the network of ``spec`` in ns-3, run it, and read FlowMonitor. Blocking (seconds)."""
    n = len(spec.fap_ids)
    if not (n == len(spec.fap_positions_m) == len(spec.demand_bps)) or n == 0:
        raise ValueError(
            "fap_ids, fap_positions_m and demand_bps must be non-empty and of equal length"
        )
    bad = [
        i
        for i, d in zip(spec.fap_ids, spec.demand_bps, strict=True)
        if not (d > 0 and math.isfinite(d))
    ]
    if bad:
        raise ValueError(f"demand_bps must be finite and > 0; not so for {', '.join(bad)}")
    # ns-3 aborts the whole process on a bad attribute value, so everything is checked here first
    coords = [c for p in (*spec.fap_positions_m, spec.fgw_position_m) for c in p]
    if len(spec.fgw_position_m) != 3 or any(len(p) != 3 for p in spec.fap_positions_m):
        raise ValueError("positions must be (x, y, z) in metres")
    if not all(math.isfinite(c) for c in coords):
        raise ValueError("positions must be finite")
    if not math.isfinite(spec.tx_power_dbm):
        raise ValueError(f"tx_power_dbm must be finite, not {spec.tx_power_dbm}")
    if spec.rng_run < 1:
        raise ValueError(f"rng_run must be 1 or more, not {spec.rng_run}")
    k = 1 + len(spec.more_fgw_positions_m)
    if any(len(p) != 3 or not all(math.isfinite(c) for c in p) for p in spec.more_fgw_positions_m):
        raise ValueError("more_fgw_positions_m must be finite (x, y, z) in metres")
    if spec.fap_gateway and (
        len(spec.fap_gateway) != n or any(not 0 <= g < k for g in spec.fap_gateway)
    ):
        raise ValueError(f"fap_gateway must give one FGW index in 0..{k - 1} per FAP")
    with _lock:
        ns = _import_ns3()
        import cppyy  # type: ignore[import-not-found,import-untyped]

        t0 = time.perf_counter()
        try:
            return _run(ns, cppyy.gbl.fgwp_eval, spec, t0)
        finally:
            ns.Simulator.Destroy()
            cppyy.gbl.fgwp_eval.ClearFlows()


def _run(ns, flows_cpp, spec: RunSpec, t0: float) -> RunResult:
    s = spec.setup
    n = len(spec.fap_ids)
    ns.RngSeedManager.SetSeed(s.rng_seed)
    ns.RngSeedManager.SetRun(spec.rng_run)

    more = len(spec.more_fgw_positions_m)
    nodes = ns.NodeContainer()
    nodes.Create(n + 1 + more)  # node 0 is the FGW, node i the FAP i-1, node n + k FGW k >= 1
    wifi = ns.WifiHelper()
    wifi.SetStandard(ns.WIFI_STANDARD_80211ac)
    wifi.SetRemoteStationManager("ns3::IdealWifiManager")
    wifi.ConfigHtOptions("ShortGuardIntervalSupported", ns.BooleanValue(False))  # 800 ns GI
    channel = ns.YansWifiChannelHelper()
    channel.SetPropagationDelay("ns3::ConstantSpeedPropagationDelayModel")
    channel.AddPropagationLoss(
        "ns3::FriisPropagationLossModel", "Frequency", ns.DoubleValue(s.frequency_hz)
    )
    phy = ns.YansWifiPhyHelper()
    phy.SetChannel(channel.Create())
    number, width, _ = CHANNELS[s.mcs_table]
    phy.Set("ChannelSettings", ns.StringValue(f"{{{number}, {width}, BAND_5GHZ, 0}}"))
    phy.Set("Antennas", ns.UintegerValue(1))
    phy.Set("MaxSupportedTxSpatialStreams", ns.UintegerValue(1))
    phy.Set("MaxSupportedRxSpatialStreams", ns.UintegerValue(1))
    phy.Set("TxPowerStart", ns.DoubleValue(spec.tx_power_dbm))
    phy.Set("TxPowerEnd", ns.DoubleValue(spec.tx_power_dbm))
    phy.Set("TxPowerLevels", ns.UintegerValue(1))
    phy.Set("RxNoiseFigure", ns.DoubleValue(s.noise_figure_db()))
    mac = ns.WifiMacHelper()
    mac.SetType("ns3::AdhocWifiMac")
    devices = wifi.Install(phy, mac, nodes)
    wifi.AssignStreams(devices, 0)

    positions = ns.ListPositionAllocator()
    positions.Add(ns.Vector(*map(float, spec.fgw_position_m)))
    for p in (*spec.fap_positions_m, *spec.more_fgw_positions_m):
        positions.Add(ns.Vector(*map(float, p)))
    mobility = ns.MobilityHelper()
    mobility.SetPositionAllocator(positions)
    mobility.SetMobilityModel("ns3::ConstantPositionMobilityModel")
    mobility.Install(nodes)

    ns.InternetStackHelper().Install(nodes)
    addresses = ns.Ipv4AddressHelper()
    addresses.SetBase(ns.Ipv4Address("10.1.0.0"), ns.Ipv4Mask("255.255.0.0"))
    interfaces = addresses.Assign(devices)
    ns.NeighborCacheHelper().PopulateNeighborCache()  # or flows stall on ARP at the start

    sink = ns.PacketSinkHelper(
        "ns3::UdpSocketFactory", ns.InetSocketAddress(ns.Ipv4Address.GetAny(), _PORT).ConvertTo()
    )
    fgw_nodes = [0] + [n + k for k in range(1, more + 1)]
    for node in fgw_nodes:
        sink.Install(nodes.Get(node)).Start(ns.Seconds(0.0))
    fgw_address = [interfaces.GetAddress(node) for node in fgw_nodes]
    gateway_of = spec.fap_gateway or (0,) * n
    stop_s = s.start_s + s.duration_s
    address_of: dict[str, int] = {}
    for i in range(n):
        flows_cpp.StartPoissonFlow(
            nodes.Get(i + 1),
            fgw_address[gateway_of[i]],
            _PORT,
            float(spec.demand_bps[i]),
            s.packet_size_bytes,
            s.start_s,
            stop_s,
            10_000 + i,
        )
        address_of[str(interfaces.GetAddress(i + 1))] = i

    monitor_helper = ns.FlowMonitorHelper()
    monitor = monitor_helper.InstallAll()
    ns.Simulator.Stop(ns.Seconds(stop_s + s.drain_s))
    ns.Simulator.Run()
    monitor.CheckForLostPackets()
    classifier = ns.DynamicCast["Ipv4FlowClassifier"](monitor_helper.GetClassifier())

    tx = [0] * n
    rx = [0] * n
    delay_sum = [0.0] * n
    first_tx = [math.inf] * n
    last_rx = [-math.inf] * n
    for entry in monitor.GetFlowStats():
        five = classifier.FindFlow(entry.first)
        source = address_of.get(str(five.sourceAddress))
        if source is None or five.destinationPort != _PORT:
            continue
        i = source
        st = entry.second
        tx[i] += int(st.txPackets)
        rx[i] += int(st.rxPackets)
        delay_sum[i] += float(st.delaySum.GetSeconds())
        if st.txPackets:
            first_tx[i] = min(first_tx[i], float(st.timeFirstTxPacket.GetSeconds()))
        if st.rxPackets:
            last_rx[i] = max(last_rx[i], float(st.timeLastRxPacket.GetSeconds()))

    bits = 8.0 * s.packet_size_bytes

    def window_s(i: int | None) -> float:
        # from the first packet sent to the last received, and never shorter than the traffic
        # time: a backlog drained after the sources stop does not inflate the rate
        a = min(first_tx) if i is None else first_tx[i]
        b = max(last_rx) if i is None else last_rx[i]
        return max(s.duration_s, b - a) if math.isfinite(a) and math.isfinite(b) else s.duration_s

    flows = tuple(
        FlowResult(
            fap_id=spec.fap_ids[i],
            demand_bps=float(spec.demand_bps[i]),
            tx_packets=tx[i],
            rx_packets=rx[i],
            throughput_bps=rx[i] * bits / window_s(i),
            mean_delay_s=delay_sum[i] / rx[i] if rx[i] else float("nan"),
        )
        for i in range(n)
    )
    total_rx = sum(rx)
    return RunResult(
        flows=flows,
        offered_bps=float(sum(spec.demand_bps)),
        throughput_bps=total_rx * bits / window_s(None),
        mean_delay_s=sum(delay_sum) / total_rx if total_rx else float("nan"),
        events_wall_s=time.perf_counter() - t0,
    )


def link_curve(
    snr_values_db, setup: NetworkSetup, tx_power_dbm: float = 10.0, offered_bps: float = 950e6
) -> list[tuple[float, float]]:
    """(SNR by the link budget, ns-3 UDP throughput) of one saturated FAP at each SNR.

    Shows which rate ns-3's IdealWifiManager and error model reach at a given SNR, to set side by
    side with the MCS table the placement plans with (``fgwp-mav evaluate-link``).
    """
    from ..radio import k_db, max_distance_m

    k = k_db(setup.frequency_hz, setup.noise_dbm)
    out = []
    for snr in snr_values_db:
        d = float(max_distance_m(tx_power_dbm, float(snr), k))
        spec = RunSpec(
            ("fap",), ((d, 0.0, 10.0),), (offered_bps,), (0.0, 0.0, 10.0), tx_power_dbm, 1, setup
        )
        out.append((float(snr), simulate(spec).throughput_bps))
    return out
