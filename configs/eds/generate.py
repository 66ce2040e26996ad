"""Generate the CiA 402 drive EDS files of the rover (``cia402_cst.eds``, ``cia402_csp.eds``).

Run ``python configs/eds/generate.py`` after editing; the generated files are committed.
Both describe the same drive (objects per DESIGN.md §3); they differ only in the default
mode of operation (0x6060: 10 CST / 8 CSP) and the default RPDO1 mapping (0x6071 target
torque I16 / 0x607A target position I32).
"""

from __future__ import annotations

from pathlib import Path

U8, U16, U32, I8, I16, I32, VSTR = 0x5, 0x6, 0x7, 0x2, 0x3, 0x4, 0x9


def var(index: int, name: str, dtype: int, access: str, default: str, pdo: bool = False,
        sub: int | None = None) -> str:
    """One EDS variable section (``[iiii]`` or ``[iiiisubN]``) with its data type and default."""
    head = f"[{index:04X}]" if sub is None else f"[{index:04X}sub{sub:X}]"
    return (f"{head}\nParameterName={name}\nObjectType=0x7\nDataType=0x{dtype:04X}\n"
            f"AccessType={access}\nDefaultValue={default}\nPDOMapping={int(pdo)}\n")


def record(index: int, name: str, subs: list[tuple[str, int, str, str]]) -> str:
    """A RECORD object: sub-index 0 (highest sub-index) plus one variable per ``subs`` entry."""
    out = [f"[{index:04X}]\nParameterName={name}\nObjectType=0x9\nSubNumber={len(subs) + 1}\n"]
    out.append(var(index, "Highest sub-index supported", U8, "ro", str(len(subs)), sub=0))
    for i, (n, dt, acc, dflt) in enumerate(subs, start=1):
        out.append(var(index, n, dt, acc, dflt, sub=i))
    return "\n".join(out)


def mapping(index: int, name: str, entries: list[int]) -> str:
    """A PDO mapping record (4 entries; ``entries`` are the mapped objects, the rest 0)."""
    out = [f"[{index:04X}]\nParameterName={name}\nObjectType=0x9\nSubNumber=5\n"]
    out.append(var(index, "Number of mapped objects", U8, "rw", str(len(entries)), sub=0))
    for i in range(1, 5):
        dflt = f"0x{entries[i - 1]:08X}" if i <= len(entries) else "0x00000000"
        out.append(var(index, f"Mapped object {i}", U32, "rw", dflt, sub=i))
    return "\n".join(out)


def pdo_comm(index: int, name: str, cob: str, ttype: int) -> str:
    """A PDO communication record: COB-ID and transmission type."""
    return record(index, name, [("COB-ID", U32, "rw", cob), ("Transmission type", U8, "rw",
                                                                 str(ttype))])


def eds(mode: str) -> str:
    """The whole EDS text of a CiA 402 drive in ``mode`` (``cst`` or ``csp``)."""
    cst = mode == "cst"
    rpdo_map = [0x60400010, 0x60710010] if cst else [0x60400010, 0x607A0020]
    objects = [
        var(0x1000, "Device type", U32, "ro", "0x00020192"),
        var(0x1001, "Error register", U8, "ro", "0"),
        record(0x1016, "Consumer heartbeat time", [("Consumer heartbeat time 1", U32, "rw",
                                                    "0x007F0032")]),
        var(0x1017, "Producer heartbeat time", U16, "rw", "20"),
        record(0x1018, "Identity object", [("Vendor-ID", U32, "ro", "0x00000000"),
                                           ("Product code", U32, "ro", "0x00000402"),
                                           ("Revision number", U32, "ro", "0x00010000"),
                                           ("Serial number", U32, "ro", "0x00000000")]),
        pdo_comm(0x1400, "RPDO1 communication parameter", "$NODEID+0x200", 1),
        mapping(0x1600, "RPDO1 mapping parameter", rpdo_map),
        pdo_comm(0x1800, "TPDO1 communication parameter", "$NODEID+0x180", 1),
        pdo_comm(0x1801, "TPDO2 communication parameter", "$NODEID+0x280", 1),
        mapping(0x1A00, "TPDO1 mapping parameter", [0x60410010, 0x60640020, 0x60770010]),
        mapping(0x1A01, "TPDO2 mapping parameter", [0x606C0020, 0x603F0010, 0x60610008]),
        var(0x603F, "Error code", U16, "ro", "0", pdo=True),
        var(0x6007, "Abort connection option code", I16, "rw", "3"),
        var(0x6040, "Controlword", U16, "rw", "0", pdo=True),
        var(0x6041, "Statusword", U16, "ro", "0", pdo=True),
        var(0x605A, "Quick stop option code", I16, "rw", "2"),
        var(0x6085, "Quick stop deceleration", U32, "rw", "100000"),
        var(0x2110, "Holding brake torque", U16, "rw", "1500"),
        var(0x6060, "Modes of operation", I8, "rw", "10" if cst else "8", pdo=True),
        var(0x6061, "Modes of operation display", I8, "ro", "0", pdo=True),
        var(0x6064, "Position actual value", I32, "ro", "0", pdo=True),
        var(0x606C, "Velocity actual value", I32, "ro", "0", pdo=True),
        var(0x6071, "Target torque", I16, "rw", "0", pdo=True),
        var(0x6072, "Max torque", U16, "rw", "1000", pdo=True),
        var(0x6076, "Motor rated torque", U32, "rw", "100"),
        var(0x6077, "Torque actual value", I16, "ro", "0", pdo=True),
        var(0x607A, "Target position", I32, "rw", "0", pdo=True),
    ]
    indices = sorted(int(o[1:5], 16) for o in objects)
    mandatory = [i for i in indices if i in (0x1000, 0x1001, 0x1018)]
    optional = [i for i in indices if i not in mandatory and i < 0x2000 or i >= 0x6000]
    optional = [i for i in optional if i not in mandatory]
    manufacturer = [i for i in indices if 0x2000 <= i < 0x6000]

    def listing(name: str, idx: list[int]) -> str:
        lines = [f"[{name}]", f"SupportedObjects={len(idx)}"]
        lines += [f"{n}=0x{i:04X}" for n, i in enumerate(idx, start=1)]
        return "\n".join(lines) + "\n"

    header = (
        f"[FileInfo]\nFileName=cia402_{mode}.eds\nFileVersion=1\nFileRevision=0\nEDSVersion=4.0\n"
        f"Description=rover_hil CiA 402 drive ({mode.upper()}), generated by generate.py\n"
        "CreatedBy=rover_hil\n\n"
        "[DeviceInfo]\nVendorName=rover_hil\nVendorNumber=0\n"
        f"ProductName=rover_hil CiA 402 {mode.upper()} drive\nProductNumber=0x402\n"
        "RevisionNumber=0x00010000\nBaudRate_10=0\nBaudRate_20=0\nBaudRate_50=0\n"
        "BaudRate_125=1\nBaudRate_250=1\nBaudRate_500=1\nBaudRate_800=0\nBaudRate_1000=1\n"
        "SimpleBootUpMaster=0\nSimpleBootUpSlave=1\nGranularity=8\nDynamicChannelsSupported=0\n"
        "GroupMessaging=0\nNrOfRXPDO=1\nNrOfTXPDO=2\nLSS_Supported=0\n\n"
        "[DummyUsage]\nDummy0001=0\nDummy0002=0\nDummy0003=0\nDummy0004=0\nDummy0005=0\n"
        "Dummy0006=0\nDummy0007=0\n\n"
    )
    return (header + listing("MandatoryObjects", mandatory) + "\n"
            + listing("OptionalObjects", optional) + "\n" + listing("ManufacturerObjects", manufacturer)
            + "\n" + "\n".join(objects))


if __name__ == "__main__":
    here = Path(__file__).resolve().parent
    for m in ("cst", "csp"):
        (here / f"cia402_{m}.eds").write_text(eds(m))
