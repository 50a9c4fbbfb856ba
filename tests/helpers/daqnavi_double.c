/* Test double of Advantech DAQNavi for Linux (libbiodaq.so): the functions
 * Advantech's Python wrapper (Automation.BDaq.BDaqApi) binds, with the same
 * signatures. It is a USB-4716-like device: 16 analog inputs, 2 analog
 * outputs, 16-bit converters. The device present is the description in the
 * region shared with the test (shared.h, file named by QTSD_DAQNAVI_REGION). */
#include <math.h>
#include <stdlib.h>
#include <wchar.h>
#include "shared.h"

typedef uint32_t ErrorCode;
enum { Success = 0, ErrorHandleNotValid = 0xE0000000u, ErrorParamOutOfRange = 0xE0000001u,
       ErrorParamNotSpted = 0xE0000002u, ErrorBufferIsNull = 0xE0000005u, ErrorBufferTooSmall = 0xE0000006u,
       ErrorPropValueNotSpted = 0xE000000Eu, ErrorDeviceNotOpened = 0xE0000014u,
       ErrorDeviceNotExist = 0xE0000015u };
enum { SceInstantAi = 1, SceInstantAo = 8, SceInstantDo = 64 };
enum { DO_PORTS = 2 }; /* the USB-4716's 16 digital outputs: two ports of 8 lines */
enum { V_Neg10To10 = 1, V_Neg5To5 = 2, V_0To10 = 7, V_0To5 = 8 };

typedef struct { int32_t DeviceNumber; int32_t DeviceMode; int32_t ModuleIndex; wchar_t Description[64]; } DeviceInformation;

typedef struct ctrl ctrl;
typedef struct { ctrl *owner; int index; int32_t range; } channel;
typedef struct { int32_t length; channel *items; } tarray;
struct ctrl { int32_t scenario; qtsd_shared *s; tarray channels; channel items[16]; };

static int range_limits(int32_t vr, double *lo, double *hi) {
    switch (vr) {
    case V_Neg10To10: *lo = -10; *hi = 10; return 1;
    case V_Neg5To5: *lo = -5; *hi = 5; return 1;
    case V_0To10: *lo = 0; *hi = 10; return 1;
    case V_0To5: *lo = 0; *hi = 5; return 1;
    }
    return 0;
}

void *TDaqCtrlBase_Create(int32_t scenario) {
    ctrl *c;
    int i, n;
    if (scenario != SceInstantAi && scenario != SceInstantAo && scenario != SceInstantDo) return 0;
    c = calloc(1, sizeof *c);
    c->scenario = scenario;
    n = scenario == SceInstantAi ? 16 : 2;
    for (i = 0; i < n; i++) {
        c->items[i].owner = c;
        c->items[i].index = i;
        c->items[i].range = scenario == SceInstantAi ? V_Neg10To10 : V_0To5; /* power-up defaults */
    }
    c->channels.length = 0; /* no channels until a device is selected */
    c->channels.items = c->items;
    return c;
}

void TDaqCtrlBase_Dispose(void *obj) {
    ctrl *c = obj;
    if (c == 0) return;
    if (c->s) { c->s->closes++; munmap(c->s, sizeof *c->s); }
    free(c);
}

ErrorCode TDaqCtrlBase_setSelectedDevice(void *obj, DeviceInformation *info) {
    ctrl *c = obj;
    qtsd_shared *s;
    if (c == 0) return ErrorHandleNotValid;
    s = qtsd_map(getenv("QTSD_DAQNAVI_REGION"));
    if (s == 0) return ErrorDeviceNotExist;
    if (s->vanished || wcsncmp(info->Description, (const wchar_t *)s->description, 64) != 0) {
        munmap(s, sizeof *s);
        return ErrorDeviceNotExist;
    }
    if (c->s) munmap(c->s, sizeof *c->s);
    c->s = s;
    c->channels.length = c->scenario == SceInstantAi ? 16 : c->scenario == SceInstantAo ? 2 : 0;
    if (c->scenario == SceInstantAi) s->opens++;
    return Success;
}

static void *channels(void *obj, int32_t scenario) {
    ctrl *c = obj;
    return c && c->scenario == scenario ? &c->channels : 0;
}
static int32_t channel_count(void *obj, int32_t scenario) {
    ctrl *c = obj;
    return c && c->scenario == scenario ? c->channels.length : 0;
}
void *TAiCtrlBase_getChannels(void *obj) { return channels(obj, SceInstantAi); }
int32_t TAiCtrlBase_getChannelCount(void *obj) { return channel_count(obj, SceInstantAi); }
void *TAoCtrlBase_getChannels(void *obj) { return channels(obj, SceInstantAo); }
int32_t TAoCtrlBase_getChannelCount(void *obj) { return channel_count(obj, SceInstantAo); }

int32_t TArray_getLength(void *arr) { return arr ? ((tarray *)arr)->length : 0; }
void *TArray_getItem(void *arr, int32_t index) {
    tarray *a = arr;
    return a && index >= 0 && index < a->length ? &a->items[index] : 0;
}

static ErrorCode set_range(void *chan, int32_t vr, int32_t scenario) {
    channel *ch = chan;
    double lo, hi;
    if (ch == 0 || ch->owner->scenario != scenario) return ErrorHandleNotValid;
    if (!range_limits(vr, &lo, &hi) || (scenario == SceInstantAo && lo < 0)) return ErrorPropValueNotSpted;
    ch->range = vr;
    if (scenario == SceInstantAi) ch->owner->s->ai_range[ch->index] = vr;
    else ch->owner->s->ao_range[ch->index] = vr;
    return Success;
}
ErrorCode TAiChannel_setValueRange(void *chan, int32_t vr) { return set_range(chan, vr, SceInstantAi); }
ErrorCode TAoChannel_setValueRange(void *chan, int32_t vr) { return set_range(chan, vr, SceInstantAo); }

static ErrorCode io_check(ctrl *c, int32_t scenario, int32_t start, int32_t count, void *buf) {
    if (c == 0 || c->scenario != scenario) return ErrorHandleNotValid;
    if (c->s == 0) return ErrorDeviceNotOpened;
    if (buf == 0 || start < 0 || count < 1 || start + count > c->channels.length) return ErrorParamOutOfRange;
    if (c->s->vanished) return ErrorDeviceNotExist;
    if (qtsd_io_fails(c->s)) return c->s->fail_code;
    return Success;
}

ErrorCode TInstantAiCtrl_ReadAny(void *obj, int32_t chStart, int32_t chCount, void *dataRaw, double *dataScaled) {
    ctrl *c = obj;
    int32_t i;
    double lo, hi, code;
    ErrorCode e = io_check(c, SceInstantAi, chStart, chCount, dataScaled);
    if (e >= 0xC0000000u) return e; /* an error; a warning (0xA...) still delivers the data */
    for (i = chStart; i < chStart + chCount; i++) {
        /* 16-bit ADC over the channel's range, saturating at its ends */
        range_limits(c->items[i].range, &lo, &hi);
        code = floor((c->s->ai_v[i] - lo) / (hi - lo) * 65535 + 0.5);
        code = code < 0 ? 0 : code > 65535 ? 65535 : code;
        dataScaled[i - chStart] = lo + (hi - lo) * code / 65535;
    }
    c->s->ai_reads++;
    return e;
}

ErrorCode TInstantAoCtrl_WriteAny(void *obj, int32_t chStart, int32_t chCount, void *dataRaw, double *dataScaled) {
    ctrl *c = obj;
    int32_t i;
    double lo, hi, v;
    ErrorCode e = io_check(c, SceInstantAo, chStart, chCount, dataScaled);
    if (e >= 0xC0000000u) return e;
    for (i = chStart; i < chStart + chCount; i++) {
        range_limits(c->items[i].range, &lo, &hi);
        v = dataScaled[i - chStart];
        if (!(v >= lo && v <= hi)) return ErrorParamOutOfRange; /* refused here, so a driver must clamp itself */
    }
    for (i = chStart; i < chStart + chCount; i++) c->s->ao_v[i] = dataScaled[i - chStart];
    c->s->ao_writes++;
    return e;
}

/* Digital outputs, as Advantech's Python wrapper binds them: TDioCtrlBase_getPortCount(obj) and
 * TInstantDoCtrl_WriteBit(obj, port, bit, uint8 data) (bdaqctrl.h: InstantDoCtrl_WriteBit). */
int32_t TDioCtrlBase_getPortCount(void *obj) {
    ctrl *c = obj;
    return c && c->scenario == SceInstantDo && c->s ? DO_PORTS : 0;
}

ErrorCode TInstantDoCtrl_WriteBit(void *obj, int32_t port, int32_t bit, uint8_t data) {
    ctrl *c = obj;
    if (c == 0 || c->scenario != SceInstantDo) return ErrorHandleNotValid;
    if (c->s == 0) return ErrorDeviceNotOpened;
    if (port < 0 || port >= DO_PORTS || bit < 0 || bit > 7) return ErrorParamOutOfRange;
    if (c->s->vanished) return ErrorDeviceNotExist;
    if (qtsd_io_fails(c->s)) return c->s->fail_code;
    if (data) c->s->do_ports[port] |= (uint8_t)(1u << bit);
    else c->s->do_ports[port] &= (uint8_t)~(1u << bit);
    c->s->do_writes++;
    return Success;
}

#ifndef QTSD_NO_ENUM_TO_STRING
/* bdaqctrl.h: ErrorCode AdxEnumToString(wchar_t const *enumName, int32 enumValue, int32 strLength,
 * wchar_t *strBuffer). This library knows the codes the double returns, the USB faults, and one code
 * of a newer DAQNavi release (0xE0000027) that the driver's own table from the 4.0 header lacks, so
 * a test can tell the library's answer from the table's. Built with -DQTSD_NO_ENUM_TO_STRING it is
 * an older library without the function. */
static const struct { uint32_t value; const wchar_t *name; } error_names[] = {
    { ErrorHandleNotValid, L"ErrorHandleNotValid" }, { ErrorParamOutOfRange, L"ErrorParamOutOfRange" },
    { ErrorPropValueNotSpted, L"ErrorPropValueNotSpted" }, { ErrorDeviceNotOpened, L"ErrorDeviceNotOpened" },
    { ErrorDeviceNotExist, L"ErrorDeviceNotExist" }, { 0xE0000008u, L"ErrorFuncNotSpted" },
    { 0xE0000019u, L"ErrorFuncBusy" }, { 0xE000001Cu, L"ErrorDeviceIoTimeOut" },
    { 0xE0000023u, L"ErrorDeviceCommunicationFailed" }, { 0xE0000027u, L"ErrorDeviceNotFusionable" },
};

ErrorCode AdxEnumToString(wchar_t const *enumName, int32_t enumValue, int32_t strLength, wchar_t *strBuffer) {
    size_t i;
    if (enumName == 0 || strBuffer == 0) return ErrorBufferIsNull;
    if (wcscmp(enumName, L"ErrorCode") != 0) return ErrorParamNotSpted; /* only the enum this double knows */
    for (i = 0; i < sizeof error_names / sizeof error_names[0]; i++) {
        if (error_names[i].value != (uint32_t)enumValue) continue;
        if ((int32_t)wcslen(error_names[i].name) >= strLength) return ErrorBufferTooSmall;
        wcscpy(strBuffer, error_names[i].name);
        return Success;
    }
    return ErrorParamOutOfRange; /* not a value of ErrorCode that this library knows */
}
#endif
