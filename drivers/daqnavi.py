"""Advantech DAQs (the paper's USB-4716) through DAQNavi for Linux (libbiodaq.so), with ctypes.

The exported functions are those Advantech's own Python wrapper
(Automation.BDaq.BDaqApi) binds: TDaqCtrlBase_Create / _setSelectedDevice /
_Dispose, TAiCtrlBase_getChannels, TArray_getItem, TAiChannel_setValueRange,
TInstantAiCtrl_ReadAny, TInstantAoCtrl_WriteAny and their AO twins. The four
inputs are read in one ReadAny over the span of their channel numbers.
Error codes are named by the library's AdxEnumToString when it has it.
With heartbeat_do_channel, TInstantDoCtrl_WriteBit toggles that digital output
line after every successful write, for a watchdog relay in the pump supply.
"""

from __future__ import annotations

import ctypes
import math
from typing import Annotated, Literal, Sequence

from pydantic import Field

from .base import Driver, DriverError
from .hardware import FourChannels, HardwareDriverSection, TwoChannels
from ._native import bind, load_library


class DaqNaviDriverSection(HardwareDriverSection):
    """An Advantech DAQ (the paper's USB-4716) through DAQNavi's libbiodaq.so."""

    kind: Literal["daqnavi"]
    device: Annotated[str, Field(min_length=1, max_length=63)] = "USB-4716,BID#0"
    input_channels: FourChannels = [0, 1, 2, 3]  # AI of h1..h4
    output_channels: TwoChannels = [0, 1]  # AO of pump A, pump B
    # DAQNavi ValueRange of each input: 4-20 mA x 220 ohm = 0.88-4.4 V fits 0-5 V.
    input_range: Literal["0-5V", "0-10V", "+-5V", "+-10V"] = "0-5V"
    output_range: Literal["0-5V", "0-10V"] = "0-5V"
    library: Annotated[str, Field(min_length=1)] = "libbiodaq.so"
    # A digital output line (port = line // 8, bit = line % 8) toggled after every successful write
    # of the pumps, for a watchdog relay in the pump supply (docs/safety.md, "When the DAQ is lost"). None: off.
    heartbeat_do_channel: Annotated[int, Field(ge=0, le=255)] | None = None


SCE_INSTANT_AI = 1
SCE_INSTANT_AO = 8
SCE_INSTANT_DO = 64
MODE_WRITE = 1  # AccessMode.ModeWrite: this process configures and drives the device
MAX_DEVICE_DESC_LEN = 64
# ValueRange codes of DAQNavi and the volts they span.
VALUE_RANGES = {"+-10V": (1, -10.0, 10.0), "+-5V": (2, -5.0, 5.0), "0-10V": (7, 0.0, 10.0), "0-5V": (8, 0.0, 5.0)}
# Every ErrorCode of DAQNavi's bdaqctrl.h (DAQNavi 4.0, DAQ_NAVI_VER 0x400; the same 53 codes as
# Advantech's Python wrapper Automation/BDaq/__init__.py, class ErrorCode). Both ranges are
# contiguous in the header. The library's own AdxEnumToString names a code first; this table
# is for a library without it, or one that cannot name the code.
_WARNINGS = ("WarningIntrNotAvailable", "WarningParamOutOfRange", "WarningPropValueOutOfRange",
             "WarningPropValueNotSpted", "WarningPropValueConflict", "WarningVrgOfGroupNotSame",
             "WarningPropPartialFailed", "WarningFuncStopped", "WarningFuncTimeout", "WarningCacheOverflow",
             "WarningBurnout", "WarningRecordEnd", "WarningProfileNotValid")  # from 0xA0000000
_ERRORS = ("ErrorHandleNotValid", "ErrorParamOutOfRange", "ErrorParamNotSpted", "ErrorParamFmtUnexpted",
           "ErrorMemoryNotEnough", "ErrorBufferIsNull", "ErrorBufferTooSmall", "ErrorDataLenExceedLimit",
           "ErrorFuncNotSpted", "ErrorEventNotSpted", "ErrorPropNotSpted", "ErrorPropReadOnly",
           "ErrorPropValueConflict", "ErrorPropValueOutOfRange", "ErrorPropValueNotSpted", "ErrorPrivilegeNotHeld",
           "ErrorPrivilegeNotAvailable", "ErrorDriverNotFound", "ErrorDriverVerMismatch",
           "ErrorDriverCountExceedLimit", "ErrorDeviceNotOpened", "ErrorDeviceNotExist", "ErrorDeviceUnrecognized",
           "ErrorConfigDataLost", "ErrorFuncNotInited", "ErrorFuncBusy", "ErrorIntrNotAvailable",
           "ErrorDmaNotAvailable", "ErrorDeviceIoTimeOut", "ErrorSignatureNotMatch", "ErrorFuncConflictWithBfdAi",
           "ErrorVrgNotAvailableInSeMode", "ErrorVrgNotAvailableIn50ohmMode", "ErrorCouplingNotAvailableIn50ohmMode",
           "ErrorCouplingNotAvailableInIEPEMode", "ErrorDeviceCommunicationFailed", "ErrorFixNumberConflict",
           "ErrorTrigSrcConflict", "ErrorPropAllFailed")  # from 0xE0000000
ERROR_NAMES = {**{0xA0000000 + i: n for i, n in enumerate(_WARNINGS)},
               **{0xE0000000 + i: n for i, n in enumerate(_ERRORS)}, 0xE000FFFF: "ErrorUndefined"}
ENUM_NAME_LEN = 256  # the buffer Advantech's examples give AdxEnumToString


def failed(code: int) -> bool:
    """DAQNavi's BioFailed: codes from 0xC0000000 up are errors; 0xA... are warnings and the call did its work."""
    return code >= 0xC0000000


class DeviceInformation(ctypes.Structure):
    """DAQNavi's DeviceInformation (bdaqctrl.h): the device number, access mode, module index and description."""

    _fields_ = [("DeviceNumber", ctypes.c_int32), ("DeviceMode", ctypes.c_int32), ("ModuleIndex", ctypes.c_int32),
                ("Description", ctypes.c_wchar * MAX_DEVICE_DESC_LEN)]


USB_4716_BITS = 16  # Advantech USB-4716 datasheet: 16-bit analog inputs


class DaqNaviDriver(Driver):
    """The Advantech USB-4716 through DAQNavi's C library (libbiodaq), in volts."""

    name = "daqnavi"

    def __init__(self, section):
        """``section``: the DaqNaviDriverSection (device, channels, input and output ranges)."""
        self.cfg = section
        self._f = None
        self._enum_to_string = None
        self._ai = self._ao = self._do = None
        self._heartbeat_level = 0
        ins = section.input_channels
        self._ai_start, self._ai_count = min(ins), max(ins) - min(ins) + 1
        self._ai_buffer = (ctypes.c_double * self._ai_count)()
        self._ai_lo, self._ai_hi = VALUE_RANGES[section.input_range][1:]
        self._ao_lo, self._ao_hi = VALUE_RANGES[section.output_range][1:]
        outs = section.output_channels
        # One WriteAny when the outputs are neighbours; otherwise one per channel, never touching others.
        self._ao_contiguous = sorted(outs) == list(range(min(outs), min(outs) + 2))
        self._ao_buffer = (ctypes.c_double * 2)()

    @property
    def input_resolution_v(self) -> float:
        """The configured input range over 2^16: the USB-4716's 16-bit inputs (Advantech's datasheet)."""
        return (self._ai_hi - self._ai_lo) / 2 ** USB_4716_BITS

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
        ] + ([("TDioCtrlBase_getPortCount", i32, [h]),  # only for the heartbeat line, when there is one
              ("TInstantDoCtrl_WriteBit", u32, [h, i32, i32, ctypes.c_uint8])]
             if self.cfg.heartbeat_do_channel is not None else [])}
        # bdaqctrl.h: ErrorCode AdxEnumToString(wchar_t const *enumName, int32 enumValue, int32 strLength,
        # wchar_t *strBuffer). Only for naming errors, so a library without it still drives the device.
        self._enum_to_string = getattr(lib, "AdxEnumToString", None)
        if self._enum_to_string is not None:
            self._enum_to_string.restype = u32
            self._enum_to_string.argtypes = [ctypes.c_wchar_p, i32, i32, ctypes.c_wchar_p]

    def _code_name(self, code: int) -> str:
        """The library's name for an ErrorCode, else the header's, else 'unknown error code'."""
        if self._enum_to_string is not None:
            buf = ctypes.create_unicode_buffer(ENUM_NAME_LEN)
            # enumValue is an int32 in the header: 0xE0000019 goes over as its two's complement.
            status = self._enum_to_string("ErrorCode", ctypes.c_int32(code).value, ENUM_NAME_LEN, buf)
            if not failed(status) and buf.value and buf.value.isprintable():
                return buf.value
        return ERROR_NAMES.get(code, "unknown error code")

    def _error(self, what: str, code: int) -> DriverError:
        return DriverError(f"daqnavi: {self.cfg.device}: {what} failed: {self._code_name(code)} (0x{code:08X})")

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
                              f"{self._code_name(code)} (0x{code:08X}){hint}")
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
            if self.cfg.heartbeat_do_channel is not None:
                self._open_heartbeat()
        except DriverError:
            self.close()
            raise

    def _open_heartbeat(self) -> None:
        f, line = self._f, self.cfg.heartbeat_do_channel
        self._do = f["TDaqCtrlBase_Create"](SCE_INSTANT_DO)
        if not self._do:
            raise DriverError(f"daqnavi: {self.cfg.device}: TDaqCtrlBase_Create of the digital output control failed")
        info = DeviceInformation(-1, MODE_WRITE, 0, self.cfg.device)
        code = f["TDaqCtrlBase_setSelectedDevice"](self._do, ctypes.byref(info))
        if failed(code):
            raise DriverError(f"daqnavi: {self.cfg.device}: cannot open the device for its digital outputs: "
                              f"{self._code_name(code)} (0x{code:08X})")
        ports = f["TDioCtrlBase_getPortCount"](self._do)
        if line // 8 >= ports:
            raise DriverError(f"daqnavi: {self.cfg.device}: the device has {ports * 8} digital output lines, "
                              f"heartbeat_do_channel {line} does not exist")
        self._heartbeat_level = 0

    def _toggle_heartbeat(self) -> None:
        """One edge per successful write: a watchdog relay on this line drops when the edges stop."""
        line, level = self.cfg.heartbeat_do_channel, self._heartbeat_level ^ 1
        code = self._f["TInstantDoCtrl_WriteBit"](self._do, line // 8, line % 8, level)
        if failed(code):
            raise self._error(f"TInstantDoCtrl_WriteBit of heartbeat line {line}", code)
        self._heartbeat_level = level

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
        else:
            for ch, v in zip(chans, values):
                self._ao_buffer[0] = v
                code = write(self._ao, ch, 1, None, self._ao_buffer)
                if failed(code):
                    raise self._error(f"TInstantAoCtrl_WriteAny of output channel {ch}", code)
        if self._do is not None:
            self._toggle_heartbeat()

    def close(self) -> None:
        for attr in ("_ai", "_ao", "_do"):
            ctrl = getattr(self, attr)
            if ctrl is not None:
                setattr(self, attr, None)
                self._f["TDaqCtrlBase_Dispose"](ctrl)


def build(config, scenario=None, clock=None) -> DaqNaviDriver:
    """The registry's factory (drivers.make_driver): the driver of ``config.driver``, not opened."""
    return DaqNaviDriver(config.driver)
