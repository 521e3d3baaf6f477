/*
 * The host's floor for the rig's frame path, with no Python in it (benchmarks/host_floor.py).
 *
 * A writer thread (SCHED_FIFO priority - 1, as the twin) writes a frame of LEN bytes to the
 * master of pty A every 1/RATE s on an absolute clock. A reader thread (SCHED_FIFO priority,
 * as the control loop) waits on the slave with level-triggered epoll, reads once per wake (as
 * asyncio's reader callback does), and for each complete frame optionally spins WORK_US (a
 * stand-in for the tick's own work) and writes a CMD_LEN-byte command to the slave of pty B
 * (the SLCAN adapter's port). A drain thread (priority - 1, as the twin's SLCAN bridge) reads
 * pty B's master. Both slaves are raw, as pyserial leaves a port.
 *
 * Per frame the program saves three CLOCK_MONOTONIC stamps (ns, int64): before the write,
 * after the read that completed it, after its command's write; 0 where a frame was not read.
 * Output: OUT holds frames x 3 int64, native order, row by row.
 *
 * usage: host_floor SECONDS RATE_HZ PRIORITY LEN CMD_LEN WORK_US OUT
 * exit: 0 ok, 2 usage, 3 scheduling refused, 4 a system call failed.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <pthread.h>
#include <sched.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/epoll.h>
#include <sys/mman.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#define SYNC 0xFA

static long n_frames, frame_len, cmd_len, work_ns, period_ns;
static int prio;
static int a_master, a_slave, b_master, b_slave;
static int64_t *stamps; /* n_frames x 3 */
static atomic_int stop;

static int64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

static void die(const char *what) {
    fprintf(stderr, "host_floor: %s: %s\n", what, strerror(errno));
    exit(4);
}

static void open_pty(int *master, int *slave) {
    int m = posix_openpt(O_RDWR | O_NOCTTY);
    if (m < 0 || grantpt(m) || unlockpt(m)) die("posix_openpt");
    char *name = ptsname(m);
    if (!name) die("ptsname");
    int s = open(name, O_RDWR | O_NOCTTY | O_NONBLOCK);
    if (s < 0) die("open pty slave");
    struct termios t;
    if (tcgetattr(s, &t)) die("tcgetattr");
    cfmakeraw(&t);
    t.c_cc[VMIN] = 0;
    t.c_cc[VTIME] = 0;
    if (tcsetattr(s, TCSANOW, &t)) die("tcsetattr");
    *master = m;
    *slave = s;
}

static void *writer(void *arg) {
    (void)arg;
    unsigned char *frame = calloc(1, (size_t)frame_len);
    if (!frame) die("calloc");
    frame[0] = SYNC;
    int64_t t0 = now_ns() + 20000000; /* 20 ms for the reader to reach its wait */
    for (long i = 0; i < n_frames; i++) {
        int64_t due = t0 + i * period_ns;
        struct timespec ts = {due / 1000000000, due % 1000000000};
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {
        }
        memcpy(frame + 1, &i, sizeof i); /* frame_len > sizeof i: checked in main */
        stamps[i * 3] = now_ns();
        if (write(a_master, frame, (size_t)frame_len) != frame_len) die("write frame");
    }
    free(frame);
    return NULL;
}

static void *reader(void *arg) {
    (void)arg;
    int ep = epoll_create1(0);
    if (ep < 0) die("epoll_create1");
    struct epoll_event ev = {.events = EPOLLIN, .data.fd = a_slave};
    if (epoll_ctl(ep, EPOLL_CTL_ADD, a_slave, &ev)) die("epoll_ctl");
    unsigned char buf[8192], cmd[64];
    memset(cmd, 'T', sizeof cmd);
    long have = 0;
    while (!atomic_load(&stop)) {
        struct epoll_event got;
        int n = epoll_wait(ep, &got, 1, 100);
        if (n < 0 && errno != EINTR) die("epoll_wait");
        if (n <= 0) continue;
        ssize_t r = read(a_slave, buf + have, sizeof buf - (size_t)have);
        if (r < 0) {
            if (errno == EAGAIN || errno == EINTR) continue;
            die("read");
        }
        int64_t t_read = now_ns();
        have += r;
        long pos = 0;
        while (have - pos >= frame_len) {
            if (buf[pos] != SYNC) { /* never expected: resynchronise byte by byte */
                pos++;
                continue;
            }
            long i = 0;
            memcpy(&i, buf + pos + 1, sizeof i);
            pos += frame_len;
            if (i < 0 || i >= n_frames) continue;
            stamps[i * 3 + 1] = t_read;
            if (work_ns > 0) {
                while (now_ns() - t_read < work_ns) {
                }
            }
            if (write(b_slave, cmd, (size_t)cmd_len) != cmd_len && errno != EAGAIN)
                die("write command");
            stamps[i * 3 + 2] = now_ns();
        }
        memmove(buf, buf + pos, (size_t)(have - pos));
        have -= pos;
    }
    close(ep);
    return NULL;
}

static void *drain(void *arg) {
    (void)arg;
    unsigned char buf[4096];
    int ep = epoll_create1(0);
    if (ep < 0) die("epoll_create1");
    struct epoll_event ev = {.events = EPOLLIN, .data.fd = b_master};
    if (epoll_ctl(ep, EPOLL_CTL_ADD, b_master, &ev)) die("epoll_ctl");
    fcntl(b_master, F_SETFL, fcntl(b_master, F_GETFL) | O_NONBLOCK);
    while (!atomic_load(&stop)) {
        struct epoll_event got;
        if (epoll_wait(ep, &got, 1, 100) > 0 && read(b_master, buf, sizeof buf) < 0 &&
            errno != EAGAIN && errno != EINTR)
            die("drain read");
    }
    close(ep);
    return NULL;
}

static int start(pthread_t *t, void *(*fn)(void *), int priority) {
    pthread_attr_t attr;
    pthread_attr_init(&attr);
    if (priority > 0) {
        struct sched_param sp = {.sched_priority = priority};
        pthread_attr_setinheritsched(&attr, PTHREAD_EXPLICIT_SCHED);
        pthread_attr_setschedpolicy(&attr, SCHED_FIFO);
        pthread_attr_setschedparam(&attr, &sp);
    }
    int err = pthread_create(t, &attr, fn, NULL);
    pthread_attr_destroy(&attr);
    return err;
}

int main(int argc, char **argv) {
    if (argc != 8) {
        fprintf(stderr, "usage: host_floor SECONDS RATE_HZ PRIORITY LEN CMD_LEN WORK_US OUT\n");
        return 2;
    }
    double seconds = atof(argv[1]), rate = atof(argv[2]);
    prio = atoi(argv[3]);
    frame_len = atol(argv[4]);
    cmd_len = atol(argv[5]);
    work_ns = (long)(atof(argv[6]) * 1000.0);
    if (!(seconds > 0 && rate > 0 && rate <= 100000) || prio < 0 || prio > 98 ||
        frame_len < 1 + (long)sizeof(long) || frame_len > 4096 || cmd_len < 1 || cmd_len > 64 ||
        work_ns < 0) {
        fprintf(stderr, "host_floor: an argument is out of range\n");
        return 2;
    }
    n_frames = (long)(seconds * rate);
    period_ns = (long)(1e9 / rate);
    stamps = calloc((size_t)n_frames * 3, sizeof *stamps);
    if (!stamps) die("calloc");
    memset(stamps, 0, (size_t)n_frames * 3 * sizeof *stamps); /* touched: no fault in the run */
    open_pty(&a_master, &a_slave);
    open_pty(&b_master, &b_slave);
    if (prio > 0 && mlockall(MCL_CURRENT | MCL_FUTURE)) die("mlockall");
    pthread_t tw, tr, td;
    int below = prio > 1 ? prio - 1 : prio;
    int err = start(&tr, reader, prio);
    if (!err) err = start(&td, drain, below);
    if (!err) err = start(&tw, writer, below);
    if (err) {
        fprintf(stderr, "host_floor: SCHED_FIFO %d refused: %s\n", prio, strerror(err));
        return 3;
    }
    pthread_join(tw, NULL);
    struct timespec settle = {0, 50000000};
    nanosleep(&settle, NULL);
    atomic_store(&stop, 1);
    pthread_join(tr, NULL);
    pthread_join(td, NULL);
    FILE *out = fopen(argv[7], "wb");
    if (!out) die(argv[7]);
    if (fwrite(stamps, sizeof *stamps, (size_t)n_frames * 3, out) != (size_t)n_frames * 3)
        die("write output");
    if (fclose(out)) die("close output");
    return 0;
}
