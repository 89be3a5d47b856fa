"""The Modbus TCP backend of ``drivers.slow_io.SlowIO``: the board's slow I/O read with pymodbus's sync client.

Register map: machine/data/modbus.toml (docs/modbus.md). Every reading is one request (a whole span of registers
at once); the values are as fresh as the board's last register update (``identity()['uptime_s']``). A server
that is not there, or stops answering, raises ``SlowIOUnavailable`` (a ``ConnectionError``) naming host:port;
a request the board refuses raises ``SlowIORefused`` with the Modbus exception code.
"""

from __future__ import annotations

from pymodbus.client import ModbusTcpClient
from pymodbus.exceptions import ModbusException

from drivers.slow_io import SlowIO
from machine.modbus import RegisterMap, SlowIORefused

_READ = {"input": "read_input_registers", "holding": "read_holding_registers", "coil": "read_coils",
         "discrete": "read_discrete_inputs"}


class SlowIOUnavailable(ConnectionError):
    """No answer from the board's Modbus server."""


class ModbusSlowIO(SlowIO):
    """``SlowIO`` on the board's Modbus TCP server at ``host:port``, unit ``device_id``."""

    def __init__(self, host: str = "127.0.0.1", port: int = 5020, device_id: int = 1, timeout: float = 1.0,
                 regmap: RegisterMap | None = None):
        super().__init__(regmap)
        self.host, self.port, self.device_id = host, int(port), int(device_id)
        self.client = ModbusTcpClient(host, port=self.port, timeout=timeout, retries=0)
        if not self.client.connect():
            raise SlowIOUnavailable(f"no Modbus TCP server at {host}:{self.port} (connect failed within "
                                    f"{timeout:g} s): is the plant process running with its slow I/O server?")

    def _call(self, what: str, method: str, *args, **kwargs):
        try:
            rr = getattr(self.client, method)(*args, device_id=self.device_id, **kwargs)
        except ModbusException as exc:
            raise SlowIOUnavailable(f"Modbus TCP server at {self.host}:{self.port}: {exc}") from exc
        if rr.isError():
            raise SlowIORefused(getattr(rr, "exception_code", 0), f"{self.host}:{self.port} refused {what}")
        return rr

    def _names(self, kind, address, count) -> str:
        names = [r.name for r in self.map.table(kind) if address <= r.address < address + count]
        return ", ".join(names) or f"{kind} {address}"

    def _read(self, kind, address, count):
        rr = self._call(f"reading {kind} {address}..{address + count - 1}", _READ[kind], address, count=count)
        if kind in ("coil", "discrete"):
            return [int(b) for b in rr.bits[:count]]
        return list(rr.registers)

    def _write(self, kind, address, values):
        what = f"writing {self._names(kind, address, len(values))} = {values}"
        if kind == "coil":
            if len(values) == 1:
                self._call(what, "write_coil", address, bool(values[0]))
            else:
                self._call(what, "write_coils", address, [bool(v) for v in values])
        elif len(values) == 1:
            self._call(what, "write_register", address, int(values[0]))
        else:
            self._call(what, "write_registers", address, [int(v) for v in values])

    def close(self) -> None:
        self.client.close()
