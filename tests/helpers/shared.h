/* The region a test double shares with the test (a small file both mmap).
 * The test writes the volts to serve and the failures to inject; the double
 * records what the driver wrote. Layout mirrored by tests/helpers/shared.py. */
#ifndef QTSD_SHARED_H
#define QTSD_SHARED_H
#include <stdint.h>
#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

typedef struct {
    int32_t description[64]; /* daqnavi: the device present (wchar_t, UTF-32 on Linux) */
    double ai_v[16];         /* volts at each analog input */
    double ao_v[8];          /* volts last written to each analog output */
    uint32_t ao_raw[8];      /* raw code last written (comedi) */
    int32_t ai_range[16];    /* range index the driver set, -1 = never */
    int32_t ao_range[8];
    int32_t ai_reads;        /* successful input reads (per call) */
    int32_t ao_writes;       /* successful output writes (per call) */
    int32_t io_calls;        /* every read/write call, failed or not */
    int32_t fail_at_io;      /* the io call (1-based) that starts failing; 0 = never */
    int32_t fail_count;      /* how many io calls fail from there */
    uint32_t fail_code;      /* the vendor error code (daqnavi) or errno (comedi) reported */
    int32_t vanished;        /* 1: the device has gone (unplugged) */
    int32_t opens;           /* successful opens */
    int32_t closes;
    int32_t do_writes;       /* successful digital output writes (daqnavi) */
    uint8_t do_ports[4];     /* digital output ports, one bit per line, as last written */
} qtsd_shared;

static qtsd_shared *qtsd_map(const char *path) {
    int fd;
    void *p;
    if (path == 0) return 0;
    fd = open(path, O_RDWR);
    if (fd < 0) return 0;
    p = mmap(0, sizeof(qtsd_shared), PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
    close(fd);
    return p == MAP_FAILED ? 0 : (qtsd_shared *)p;
}

/* 1 if this io call is one the test asked to fail. */
static int qtsd_io_fails(qtsd_shared *s) {
    int n = ++s->io_calls;
    return s->fail_at_io > 0 && n >= s->fail_at_io && n < s->fail_at_io + s->fail_count;
}
#endif
