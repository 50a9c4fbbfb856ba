/* Test double of comedilib (libcomedi.so.0): the same exported functions and
 * signatures, for a PCI-1716-like board. The "device node" passed to
 * comedi_open is the file of the region shared with the test (shared.h).
 * Subdevice 0 is DIO, 1 analog input (16 channels, 16 bit), 2 analog output
 * (2 channels, 16 bit), so that finding the subdevices is exercised. */
#include <errno.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include "shared.h"

typedef unsigned int lsampl_t;
typedef struct { double min; double max; unsigned int unit; } comedi_range;
typedef struct { qtsd_shared *s; int open; } comedi_t;

enum { SUBD_AI = 1, SUBD_AO = 2, SUBD_DIO = 5 };
static const int subdevice_type[3] = {SUBD_DIO, SUBD_AI, SUBD_AO};
static comedi_range ai_ranges[] = {
    {-10, 10, 0}, {-5, 5, 0}, {-2.5, 2.5, 0}, {-1.25, 1.25, 0}, {-0.625, 0.625, 0},
    {0, 10, 0}, {0, 5, 0}, {0, 2.5, 0}, {0, 1.25, 0},
};
static comedi_range ao_ranges[] = {{0, 5, 0}, {0, 10, 0}, {-5, 5, 0}, {-10, 10, 0}};
#define N_AI_RANGES (int)(sizeof ai_ranges / sizeof ai_ranges[0])
#define N_AO_RANGES (int)(sizeof ao_ranges / sizeof ao_ranges[0])
#define MAXDATA 65535u

static __thread int last_errno;

int comedi_errno(void) { return last_errno; }

const char *comedi_strerror(int errnum) { return strerror(errnum); }

static int fail(int e) { last_errno = e; return -1; }

comedi_t *comedi_open(const char *filename) {
    comedi_t *it;
    qtsd_shared *s = qtsd_map(filename);
    if (s == 0) { last_errno = errno; return 0; }
    if (s->vanished) { munmap(s, sizeof *s); last_errno = ENODEV; return 0; }
    it = calloc(1, sizeof *it);
    it->s = s;
    it->open = 1;
    s->opens++;
    return it;
}

int comedi_close(comedi_t *it) {
    if (it == 0) return fail(EINVAL);
    it->s->closes++;
    munmap(it->s, sizeof *it->s);
    free(it);
    return 0;
}

static int bad_subdevice(comedi_t *it, unsigned int subdevice, int type) {
    return it == 0 || subdevice > 2 || subdevice_type[subdevice] != type;
}

int comedi_find_subdevice_by_type(comedi_t *it, int type, unsigned int start_subdevice) {
    unsigned int i;
    if (it == 0) return fail(EINVAL);
    for (i = start_subdevice; i < 3; i++)
        if (subdevice_type[i] == type) return (int)i;
    return fail(ENODEV);
}

int comedi_get_subdevice_type(comedi_t *it, unsigned int subdevice) {
    if (it == 0 || subdevice > 2) return fail(EINVAL);
    return subdevice_type[subdevice];
}

int comedi_get_n_channels(comedi_t *it, unsigned int subdevice) {
    if (it == 0 || subdevice > 2) return fail(EINVAL);
    return subdevice_type[subdevice] == SUBD_AI ? 16 : subdevice_type[subdevice] == SUBD_AO ? 2 : 16;
}

int comedi_get_n_ranges(comedi_t *it, unsigned int subdevice, unsigned int channel) {
    if (it == 0 || subdevice > 2) return fail(EINVAL);
    if (subdevice_type[subdevice] == SUBD_AI) return N_AI_RANGES;
    if (subdevice_type[subdevice] == SUBD_AO) return N_AO_RANGES;
    return 1;
}

comedi_range *comedi_get_range(comedi_t *it, unsigned int subdevice, unsigned int channel, unsigned int range) {
    if (it == 0 || subdevice > 2) { last_errno = EINVAL; return 0; }
    if (subdevice_type[subdevice] == SUBD_AI && range < (unsigned)N_AI_RANGES) return &ai_ranges[range];
    if (subdevice_type[subdevice] == SUBD_AO && range < (unsigned)N_AO_RANGES) return &ao_ranges[range];
    last_errno = EINVAL;
    return 0;
}

lsampl_t comedi_get_maxdata(comedi_t *it, unsigned int subdevice, unsigned int channel) {
    if (it == 0 || subdevice > 2) { last_errno = EINVAL; return 0; }
    return subdevice_type[subdevice] == SUBD_DIO ? 1 : MAXDATA;
}

int comedi_data_read(comedi_t *it, unsigned int subdevice, unsigned int chan, unsigned int range,
                     unsigned int aref, lsampl_t *data) {
    comedi_range *r;
    double code;
    if (bad_subdevice(it, subdevice, SUBD_AI) || chan >= 16 || range >= (unsigned)N_AI_RANGES || data == 0)
        return fail(EINVAL);
    if (it->s->vanished) return fail(ENODEV);
    if (qtsd_io_fails(it->s)) return fail((int)it->s->fail_code);
    /* A 16-bit ADC: the volts at the pin quantised over the range, saturating at its ends. */
    r = &ai_ranges[range];
    code = floor((it->s->ai_v[chan] - r->min) / (r->max - r->min) * MAXDATA + 0.5);
    *data = code < 0 ? 0 : code > MAXDATA ? MAXDATA : (lsampl_t)code;
    it->s->ai_range[chan] = (int)range;
    it->s->ai_reads++;
    return 1;
}

int comedi_data_write(comedi_t *it, unsigned int subdevice, unsigned int chan, unsigned int range,
                      unsigned int aref, lsampl_t data) {
    comedi_range *r;
    if (bad_subdevice(it, subdevice, SUBD_AO) || chan >= 2 || range >= (unsigned)N_AO_RANGES || data > MAXDATA)
        return fail(EINVAL);
    if (it->s->vanished) return fail(ENODEV);
    if (qtsd_io_fails(it->s)) return fail((int)it->s->fail_code);
    r = &ao_ranges[range];
    it->s->ao_raw[chan] = data;
    it->s->ao_v[chan] = r->min + (r->max - r->min) * data / MAXDATA;
    it->s->ao_range[chan] = (int)range;
    it->s->ao_writes++;
    return 1;
}
