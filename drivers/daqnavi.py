"""Advantech DAQs (the paper's USB-4716) through DAQNavi for Linux (libbiodaq.so), with ctypes.

The exported functions are those Advantech's own Python wrapper
(Automation.BDaq.BDaqApi) binds: TDaqCtrlBase_Create / _setSelectedDevice /
_Dispose, TAiCtrlBase_getChannels, TArray_getItem, TAiChannel_setValueRange,
TInstantAiCtrl_ReadAny, TInstantAoCtrl_WriteAny and their AO twins. The four
inputs are read in one ReadAny over the span of their channel numbers.
"""

from __future__ import annotations

import ctypes
import math
from typing import Sequence

from .base import Driver, DriverError
from ._native import bind, load_library

SCE_INSTANT_AI = 1
SCE_INSTANT_AO = 8
MODE_WRITE = 1  # AccessMode.ModeWrite: this process configures and drives the device
MAX_DEVICE_DESC_LEN = 64
# ValueRange codes of DAQNavi and the volts they span.
VALUE_RANGES = {"+-10V": (1, -10.0, 10.0), "+-5V": (2, -5.0, 5.0), "0-10V": (7, 0.0, 10.0), "0-5V": (8, 0.0, 5.0)}
ERROR_NAMES = {
    0xE0000000: "ErrorHandleNotValid", 0xE0000001: "ErrorParamOutOfRange", 0xE0000002: "ErrorParamNotSpted",
    0xE0000003: "ErrorParamFmtUnexpted", 0xE0000004: "ErrorMemoryNotEnough", 0xE0000005: "ErrorBufferIsNull",
    0xE0000006: "ErrorBufferTooSmall", 0xE0000007: "ErrorDataLenExceedLimit", 0xE0000008: "ErrorFuncNotSpted",
    0xE000000A: "ErrorPropNotSpted", 0xE000000D: "ErrorPropValueOutOfRange", 0xE000000E: "ErrorPropValueNotSpted",
    0xE000000F: "ErrorPrivilegeNotHeld", 0xE0000010: "ErrorPrivilegeNotAvailable", 0xE0000011: "ErrorDriverNotFound",
    0xE0000012: "ErrorDriverVerMismatch", 0xE0000014: "ErrorDeviceNotOpened", 0xE0000015: "ErrorDeviceNotExist",
    0xE0000016: "ErrorDeviceUnrecognized", 0xE0000017: "ErrorConfigDataLost",
}


def failed(code: int) -> bool:
    """DAQNavi's BioFailed: codes from 0xC0000000 up are errors; 0xA... are warnings and the call did its work."""
    return code >= 0xC0000000


class DeviceInformation(ctypes.Structure):
    _fields_ = [("DeviceNumber", ctypes.c_int32), ("DeviceMode", ctypes.c_int32), ("ModuleIndex", ctypes.c_int32),
                ("Description", ctypes.c_wchar * MAX_DEVICE_DESC_LEN)]


class DaqNaviDriver(Driver):
    name = "daqnavi"

    def __init__(self, section):
        self.cfg = section
        self._f = None
        self._ai = self._ao = None
        ins = section.input_channels
        self._ai_start, self._ai_count = min(ins), max(ins) - min(ins) + 1
        self._ai_buffer = (ctypes.c_double * self._ai_count)()
        self._ai_lo, self._ai_hi = VALUE_RANGES[section.input_range][1:]
        self._ao_lo, self._ao_hi = VALUE_RANGES[section.output_range][1:]
        outs = section.output_channels
        # One WriteAny when the outputs are neighbours; otherwise one per channel, never touching others.
        self._ao_contiguous = sorted(outs) == list(range(min(outs), min(outs) + 2))
        self._ao_buffer = (ctypes.c_double * 2)()

    def _load(self) -> None:
        if self._f is not None:
            return
        lib = load_library(self.name, self.cfg.device, self.cfg.library,
                           "install Advantech DAQNavi for Linux (it provides libbiodaq.so) or set driver.library")
        h, i32, u32, d = ctypes.c_void_p, ctypes.c_int32, ctypes.c_uint32, ctypes.POINTER(ctypes.c_double)
        self._f = {name: bind(lib, self.name, self.cfg.library, name, res, args) for name, res, args in [
            ("TDaqCtrlBase_Create", h, [i32]),
            ("TDaqCtrlBase_setSelectedDevice", u32, [h, ctypes.POINTER(DeviceInformation)]),
            ("TDaqCtrlBase_Dispose", None, [h]),
            ("TAiCtrlBase_getChannels", h, [h]),
            ("TAiCtrlBase_getChannelCount", i32, [h]),
            ("TAoCtrlBase_getChannels", h, [h]),
            ("TAoCtrlBase_getChannelCount", i32, [h]),
            ("TArray_getItem", h, [h, i32]),
            ("TAiChannel_setValueRange", u32, [h, i32]),
            ("TAoChannel_setValueRange", u32, [h, i32]),
            ("TInstantAiCtrl_ReadAny", u32, [h, i32, i32, ctypes.c_void_p, d]),
            ("TInstantAoCtrl_WriteAny", u32, [h, i32, i32, ctypes.c_void_p, d]),
        ]}

    def _error(self, what: str, code: int) -> DriverError:
        name = ERROR_NAMES.get(code, "unknown error code")
        return DriverError(f"daqnavi: {self.cfg.device}: {what} failed: {name} (0x{code:08X})")

    def _control(self, scenario: int, label: str, channels, kind: str, value_range: int):
        f = self._f
        ctrl = f["TDaqCtrlBase_Create"](scenario)
        if not ctrl:
            raise DriverError(f"daqnavi: {self.cfg.device}: TDaqCtrlBase_Create of the {label} control failed")
        setattr(self, "_" + kind, ctrl)  # owned from here, disposed by close()
        info = DeviceInformation(-1, MODE_WRITE, 0, self.cfg.device)
        code = f["TDaqCtrlBase_setSelectedDevice"](ctrl, ctypes.byref(info))
        if failed(code):
            hint = "; is it plugged in, and is the description right (e.g. USB-4716,BID#0)?" \
                if code == 0xE0000015 else ""
            raise DriverError(f"daqnavi: {self.cfg.device}: cannot open the device for its {label}s: "
                              f"{ERROR_NAMES.get(code, 'unknown error code')} (0x{code:08X}){hint}")
        count = f[f"T{kind.capitalize()}CtrlBase_getChannelCount"](ctrl)
        for ch in channels:
            if ch >= count:
                raise DriverError(f"daqnavi: {self.cfg.device}: the device has {count} {label} channels, "
                                  f"channel {ch} does not exist")
        arr = f[f"T{kind.capitalize()}CtrlBase_getChannels"](ctrl)
        for ch in channels:
            item = f["TArray_getItem"](arr, ch)
            code = f[f"T{kind.capitalize()}Channel_setValueRange"](item, value_range)
            if failed(code):
                raise self._error(f"setting the value range of {label} channel {ch}", code)

    def open(self) -> None:
        self.close()
        self._load()
        try:
            ai_channels = range(self._ai_start, self._ai_start + self._ai_count)
            self._control(SCE_INSTANT_AI, "analog input", ai_channels, "ai", VALUE_RANGES[self.cfg.input_range][0])
            self._control(SCE_INSTANT_AO, "analog output", self.cfg.output_channels, "ao",
                          VALUE_RANGES[self.cfg.output_range][0])
        except DriverError:
            self.close()
            raise

    def read_channels_v(self) -> tuple[float, float, float, float]:
        if self._ai is None:
            raise DriverError(f"daqnavi: {self.cfg.device}: cannot read: the device is not open")
        code = self._f["TInstantAiCtrl_ReadAny"](self._ai, self._ai_start, self._ai_count, None, self._ai_buffer)
        if failed(code):
            raise self._error("TInstantAiCtrl_ReadAny", code)
        out = []
        for ch in self.cfg.input_channels:
            v = self._ai_buffer[ch - self._ai_start]
            # At an end of the range the ADC has saturated: the true value is unknown (NaN, a fault).
            out.append(v if self._ai_lo < v < self._ai_hi else math.nan)
        return (out[0], out[1], out[2], out[3])

    def write_outputs_v(self, volts: Sequence[float]) -> None:
        if self._ao is None:
            raise DriverError(f"daqnavi: {self.cfg.device}: cannot write: the device is not open")
        if len(volts) != 2:
            raise ValueError(f"daqnavi: expected 2 output voltages, got {len(volts)}")
        values = []
        for v in volts:
            v = float(v)
            if not math.isfinite(v):
                raise DriverError(f"daqnavi: {self.cfg.device}: refused to write a non-finite output voltage {v}")
            values.append(min(max(v, self._ao_lo), self._ao_hi))
        chans = self.cfg.output_channels
        write = self._f["TInstantAoCtrl_WriteAny"]
        if self._ao_contiguous:
            start = min(chans)
            for ch, v in zip(chans, values):
                self._ao_buffer[ch - start] = v
            code = write(self._ao, start, 2, None, self._ao_buffer)
            if failed(code):
                raise self._error("TInstantAoCtrl_WriteAny", code)
            return
        for ch, v in zip(chans, values):
            self._ao_buffer[0] = v
            code = write(self._ao, ch, 1, None, self._ao_buffer)
            if failed(code):
                raise self._error(f"TInstantAoCtrl_WriteAny of output channel {ch}", code)

    def close(self) -> None:
        for attr in ("_ai", "_ao"):
            ctrl = getattr(self, attr)
            if ctrl is not None:
                setattr(self, attr, None)
                self._f["TDaqCtrlBase_Dispose"](ctrl)
