// gf_sim: firmware-in-the-loop harness for the gripforce UNO firmware, built on libsimavr 1.6.
//
// Runs the real firmware ELF as an ATmega328P at 16 MHz with 5 V references, feeds A0/A1 from a
// millivolt profile, bridges UART0 to a pseudo-terminal of its own and logs the sync LED.
//
//   gf_sim FIRMWARE.elf [--profile FILE] [--mv MV0,MV1] [--step] [--led-log FILE]
//          [--adc-log FILE] [--duration S] [--speed X] [--no-reset-on-open]
//          [--run-unconnected] [--slice-us US] [--corrupt-rate R] [--seed N]
//          [--disconnect-at S] [--stall-at S --stall-s W] [--verbose]
//
// stdout: first line "PTY /dev/pts/N" (open that with the host); nothing else on stdout.
// Profile file: text lines "t_s mv0 mv1" (simulated seconds since harness start, millivolts on
//   A0 and A1), ascending t_s; '#' starts a comment. Between points: linear interpolation
//   (--step: hold the previous point); before the first / after the last point: that point's
//   value. Without a profile, --mv gives constant inputs (default 2500,1250).
// LED log (--led-log): one line "t_ns state" per change of PD7 (D7), simulated time in ns.
// ADC log (--adc-log): one line "t_ns channel mv code" per conversion start, where code is the
//   10-bit result simavr will hand the firmware: min(1023, mv * 1023 / 5000).
// Simulated time counts from harness start (cycle 0) and keeps running across the resets done
//   when a host opens the pty (like the UNO's DTR auto-reset; disable with --no-reset-on-open).
// Pacing: --speed 1 (default) runs in real time, --speed X at X times real time, --speed 0 as
//   fast as possible; in every mode the simulation waits while more than 4 KiB of UART output
//   is queued for a connected host that does not read (back-pressure, nothing is dropped).
//   While no host has the pty open, simulated time stands still (--run-unconnected: it runs on
//   and the UART output is discarded, as by a USB-serial bridge nobody listens to).
// Input: bytes from the host are queued and fed to the UART only while simavr's RX FIFO is not
//   full (XON/XOFF IRQs) and the receiver is enabled. After the reset on open, bytes that arrive
//   before the firmware's first output byte (its HELLO) are dropped, as the UNO's bootloader
//   swallows them.
// Faults: --corrupt-rate R flips one random bit in each host-bound byte with probability R
//   (--seed N); --disconnect-at S (simulated seconds) or SIGUSR1 pulls the cable: the pty is
//   closed at once, without flushing, and the harness exits; --stall-at S --stall-s W freezes
//   the whole simulation for W wall seconds when simulated time reaches S (nothing is lost).
// Stops on SIGINT/SIGTERM, after --duration simulated seconds, when the parent process exits,
//   on a disconnect, or when the firmware crashes/ends (exit status 0 except 1 for a crash).

#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <pty.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/inotify.h>
#include <sys/prctl.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "avr_adc.h"
#include "avr_ioport.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"

#define F_CPU_HZ 16000000ULL
#define VREF_MV 5000
#define OUTQ_SIZE (1u << 20)
#define OUTQ_HIGH 4096u
#define INQ_SIZE (1u << 16)
#define UCSR0B_ADDR 0xC1
#define RXEN0_BIT 4

static volatile sig_atomic_t g_stop_signal = 0;
static volatile sig_atomic_t g_unplug_signal = 0;

// fault injection: corrupt host-bound bytes (one random bit flipped) with this probability
static double g_corrupt_rate = 0;
static uint64_t g_rng = 0x9E3779B97F4A7C15ULL;
static uint64_t g_bytes_corrupted;

static uint64_t rng_next(void) {  // xorshift64*
  g_rng ^= g_rng >> 12;
  g_rng ^= g_rng << 25;
  g_rng ^= g_rng >> 27;
  return g_rng * 2685821657736338717ULL;
}

static avr_t *g_avr;
static uint64_t g_cycle_offset;  // keeps simulated time monotonic across avr_reset

// profile
static double *g_pt, *g_p0, *g_p1;
static size_t g_pn, g_pcap, g_pidx;
static int g_step;
static uint32_t g_const_mv[2] = {2500, 1250};

// logs
static FILE *g_led_log, *g_adc_log;
static int g_led_state = -1;

// UART bridge
static int g_master = -1;
static int g_inotify = -1;  // IN_OPEN on the slave path: a host opened the pty (never missed)
static int g_connected = 0;
static uint64_t g_opens;
// After a reset, host bytes are dropped until the new boot's first output byte has been written
// to the pty (as the UNO's bootloader swallows what arrives while it runs): a host cannot have
// seen the HELLO before then, so nothing it sent in reply to it is lost.
static int g_boot_discard = 0;
static uint64_t g_bytes_boot_dropped;
static volatile int g_xoff = 0;
static uint8_t *g_outq;
static size_t g_out_head, g_out_tail;  // bytes [tail, head) pending, modulo OUTQ_SIZE
static uint8_t *g_inq;
static size_t g_in_head, g_in_tail;
static uint64_t g_bytes_out, g_bytes_in, g_bytes_discarded;

static uint64_t sim_cycles(void) { return g_cycle_offset + g_avr->cycle; }
static uint64_t sim_ns(void) { return sim_cycles() * 1000ULL / (F_CPU_HZ / 1000000ULL); }
static double sim_s(void) { return (double)sim_cycles() / (double)F_CPU_HZ; }

static void on_signal(int sig) {
  if (sig == SIGUSR1)
    g_unplug_signal = 1;
  else
    g_stop_signal = 1;
}

static void die(const char *msg) {
  fprintf(stderr, "gf_sim: %s\n", msg);
  exit(2);
}

// ------------------------------------------------------------------ profile
static void profile_load(const char *path) {
  FILE *f = fopen(path, "r");
  if (!f) {
    fprintf(stderr, "gf_sim: cannot open profile %s: %s\n", path, strerror(errno));
    exit(2);
  }
  char line[512];
  size_t lineno = 0;
  while (fgets(line, sizeof line, f)) {
    lineno++;
    char *hash = strchr(line, '#');
    if (hash) *hash = 0;
    double t, a, b;
    char extra;
    int n = sscanf(line, "%lf %lf %lf %c", &t, &a, &b, &extra);
    if (n <= 0) continue;  // blank line
    if (n != 3 || a < 0 || b < 0 || (g_pn && t < g_pt[g_pn - 1])) {
      fprintf(stderr, "gf_sim: %s:%zu: expected 't_s mv0 mv1' with ascending t_s\n", path,
              lineno);
      exit(2);
    }
    if (g_pn == g_pcap) {
      g_pcap = g_pcap ? 2 * g_pcap : 1024;
      g_pt = realloc(g_pt, g_pcap * sizeof *g_pt);
      g_p0 = realloc(g_p0, g_pcap * sizeof *g_p0);
      g_p1 = realloc(g_p1, g_pcap * sizeof *g_p1);
      if (!g_pt || !g_p0 || !g_p1) die("out of memory");
    }
    g_pt[g_pn] = t;
    g_p0[g_pn] = a;
    g_p1[g_pn] = b;
    g_pn++;
  }
  fclose(f);
  if (!g_pn) die("profile has no points");
}

static uint32_t profile_mv(int channel, double t) {
  if (channel > 1) return 0;
  if (!g_pn) return g_const_mv[channel];
  const double *v = channel ? g_p1 : g_p0;
  if (t <= g_pt[0]) return (uint32_t)(v[0] + 0.5);
  if (t >= g_pt[g_pn - 1]) return (uint32_t)(v[g_pn - 1] + 0.5);
  // time only moves forward, so walk from the last index (reset if time went back)
  if (g_pidx >= g_pn || g_pt[g_pidx] > t) g_pidx = 0;
  while (g_pidx + 1 < g_pn && g_pt[g_pidx + 1] <= t) g_pidx++;
  size_t i = g_pidx;
  double mv = v[i];
  if (!g_step && i + 1 < g_pn && g_pt[i + 1] > g_pt[i]) {
    double w = (t - g_pt[i]) / (g_pt[i + 1] - g_pt[i]);
    mv = v[i] + w * (v[i + 1] - v[i]);
  }
  return (uint32_t)(mv + 0.5);
}

// ------------------------------------------------------------------ simavr hooks
static void on_adc_trigger(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  union {
    avr_adc_mux_t mux;
    uint32_t v;
  } e = {.v = value};
  if (e.mux.kind != ADC_MUX_SINGLE) return;
  int ch = e.mux.src;
  uint32_t mv = profile_mv(ch, sim_s());
  if (mv > 0xFFFF) mv = 0xFFFF;
  avr_raise_irq(avr_io_getirq(g_avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0 + ch), mv);
  if (g_adc_log) {
    uint32_t code = mv * 1023u / VREF_MV;
    if (code > 1023) code = 1023;
    fprintf(g_adc_log, "%llu %d %u %u\n", (unsigned long long)sim_ns(), ch, mv, code);
  }
}

static void on_led(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  int state = value ? 1 : 0;
  if (state == g_led_state) return;
  g_led_state = state;
  if (g_led_log) {
    fprintf(g_led_log, "%llu %d\n", (unsigned long long)sim_ns(), state);
    fflush(g_led_log);
  }
}

static void on_uart_out(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  if (!g_connected) {
    g_bytes_discarded++;
    return;
  }
  size_t next = (g_out_head + 1) & (OUTQ_SIZE - 1);
  if (next == g_out_tail) {  // cannot happen with back-pressure; never silently
    g_bytes_discarded++;
    return;
  }
  uint8_t byte = (uint8_t)value;
  if (g_corrupt_rate > 0 && (double)(rng_next() >> 11) * 0x1.0p-53 < g_corrupt_rate) {
    byte ^= (uint8_t)(1u << (rng_next() >> 61));
    g_bytes_corrupted++;
  }
  g_outq[g_out_head] = byte;
  g_out_head = next;
}

// the UART hooks, the queue lengths, the pty-open watch and feed_input (shared with gf_uno.c)
#include "gf_bridge.h"

// ------------------------------------------------------------------ UART bridge
static void queues_clear(void) {
  g_out_head = g_out_tail = 0;
  g_in_head = g_in_tail = 0;
}

static void sim_reset(void) {
  uint64_t before = sim_cycles();
  avr_reset(g_avr);
  g_avr->state = cpu_Running;
  g_cycle_offset = before - g_avr->cycle;
  g_xoff = 0;
  g_boot_discard = 1;
}

// True if a host opened the slave since the last call (inotify IN_OPEN events). Needed because
// a close followed by a quick reopen can fall between two polls and leave no POLLHUP to see.
// Services the pty: connection state, host -> queue, queue -> host. wait_ms > 0 blocks up to that
// long for the pty to become writable (back-pressure).
static void bridge_service(int reset_on_open, int wait_ms) {
  struct pollfd p = {.fd = g_master, .events = POLLIN};
  if (outq_len()) p.events |= POLLOUT;
  int r = poll(&p, 1, wait_ms);
  if (r < 0) return;
  int connected = !(p.revents & POLLHUP);
  if (opened_since_last_call()) {
    // a new host session (like the UNO's DTR reset when the port is opened)
    g_opens++;
    queues_clear();
    if (reset_on_open) sim_reset();
    g_connected = connected;
    return;
  }
  if (connected != g_connected) {
    g_connected = connected;
    queues_clear();
    return;
  }
  if (!connected) return;
  if (p.revents & POLLIN) {
    uint8_t buf[512];
    size_t room = INQ_SIZE - 1 - inq_len();
    if (room > sizeof buf) room = sizeof buf;
    if (room) {
      ssize_t n = read(g_master, buf, room);
      if (g_boot_discard && n > 0) {
        g_bytes_boot_dropped += (uint64_t)n;
        n = 0;
      }
      for (ssize_t i = 0; i < n; i++) {
        g_inq[g_in_head] = buf[i];
        g_in_head = (g_in_head + 1) & (INQ_SIZE - 1);
      }
    }
  }
  while (outq_len()) {
    size_t chunk = g_out_head >= g_out_tail ? g_out_head - g_out_tail : OUTQ_SIZE - g_out_tail;
    ssize_t n = write(g_master, g_outq + g_out_tail, chunk);
    if (n <= 0) break;
    g_boot_discard = 0;
    g_bytes_out += (uint64_t)n;
    g_out_tail = (g_out_tail + (size_t)n) & (OUTQ_SIZE - 1);
  }
}

// ------------------------------------------------------------------ main
static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + ts.tv_nsec * 1e-9;
}

static void usage(void) {
  fprintf(stderr,
          "usage: gf_sim FIRMWARE.elf [--profile FILE] [--mv MV0,MV1] [--step] "
          "[--led-log FILE] [--adc-log FILE] [--duration S] [--speed X] "
          "[--no-reset-on-open] [--run-unconnected] [--slice-us US] [--corrupt-rate R] "
          "[--seed N] [--disconnect-at S] [--stall-at S --stall-s W] [--verbose]\n");
  exit(2);
}

int main(int argc, char **argv) {
  const char *elf = NULL, *led_path = NULL, *adc_path = NULL;
  double duration_s = 0, speed = 1.0, slice_us = 0, disconnect_at_s = 0;
  double stall_at_s = -1, stall_s = 0;
  int reset_on_open = 1, verbose = 0, run_unconnected = 0;
  for (int i = 1; i < argc; i++) {
    const char *a = argv[i];
    const char *val = (i + 1 < argc) ? argv[i + 1] : NULL;
    if (!strcmp(a, "--profile") && val) {
      profile_load(val);
      i++;
    } else if (!strcmp(a, "--mv") && val) {
      if (sscanf(val, "%u,%u", &g_const_mv[0], &g_const_mv[1]) != 2) usage();
      i++;
    } else if (!strcmp(a, "--step")) {
      g_step = 1;
    } else if (!strcmp(a, "--led-log") && val) {
      led_path = val;
      i++;
    } else if (!strcmp(a, "--adc-log") && val) {
      adc_path = val;
      i++;
    } else if (!strcmp(a, "--duration") && val) {
      duration_s = atof(val);
      i++;
    } else if (!strcmp(a, "--speed") && val) {
      speed = atof(val);
      if (speed < 0) usage();
      i++;
    } else if (!strcmp(a, "--no-reset-on-open")) {
      reset_on_open = 0;
    } else if (!strcmp(a, "--corrupt-rate") && val) {
      g_corrupt_rate = atof(val);
      i++;
    } else if (!strcmp(a, "--seed") && val) {
      g_rng ^= strtoull(val, NULL, 10) * 0xD1B54A32D192ED03ULL;
      if (!g_rng) g_rng = 1;
      i++;
    } else if (!strcmp(a, "--stall-at") && val) {
      stall_at_s = atof(val);
      i++;
    } else if (!strcmp(a, "--stall-s") && val) {
      stall_s = atof(val);
      i++;
    } else if (!strcmp(a, "--disconnect-at") && val) {
      disconnect_at_s = atof(val);
      i++;
    } else if (!strcmp(a, "--slice-us") && val) {
      slice_us = atof(val);
      i++;
    } else if (!strcmp(a, "--run-unconnected")) {
      run_unconnected = 1;
    } else if (!strcmp(a, "--verbose")) {
      verbose = 1;
    } else if (a[0] != '-' && !elf) {
      elf = a;
    } else {
      usage();
    }
  }
  if (!elf) usage();
  // simulated time between two services of the pty (input, output, pacing): short in real time
  // for low latency, longer when running fast to save system calls
  if (slice_us <= 0) slice_us = speed > 0 && speed <= 4 ? 1000 : 5000;
  uint64_t slice_cycles = (uint64_t)(slice_us * (F_CPU_HZ / 1000000ULL));

  pid_t parent = getppid();
  prctl(PR_SET_PDEATHSIG, SIGTERM);
  if (getppid() != parent) return 0;
  struct sigaction sa;
  memset(&sa, 0, sizeof sa);
  sa.sa_handler = on_signal;
  sigaction(SIGINT, &sa, NULL);
  sigaction(SIGTERM, &sa, NULL);
  sigaction(SIGHUP, &sa, NULL);
  sigaction(SIGUSR1, &sa, NULL);
  signal(SIGPIPE, SIG_IGN);

  // libsimavr prints chatter on stdout; keep stdout for the PTY line only.
  int out_fd = dup(STDOUT_FILENO);
  dup2(verbose ? STDERR_FILENO : open("/dev/null", O_WRONLY), STDOUT_FILENO);
  FILE *out = fdopen(out_fd, "w");

  elf_firmware_t fw;
  memset(&fw, 0, sizeof fw);
  if (elf_read_firmware(elf, &fw) != 0) {
    fprintf(stderr, "gf_sim: cannot read firmware %s\n", elf);
    return 2;
  }
  strcpy(fw.mmcu, "atmega328p");
  fw.frequency = (uint32_t)F_CPU_HZ;
  fw.vcc = fw.avcc = fw.aref = VREF_MV;
  g_avr = avr_make_mcu_by_name(fw.mmcu);
  if (!g_avr) die("simavr does not know atmega328p");
  avr_init(g_avr);
  avr_load_firmware(g_avr, &fw);
  g_avr->frequency = (uint32_t)F_CPU_HZ;
  g_avr->vcc = g_avr->avcc = g_avr->aref = VREF_MV;
  g_avr->sleep = sim_sleep_hook;
  g_avr->log = verbose ? LOG_WARNING : 0;

  uint32_t flags = 0;
  avr_ioctl(g_avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);

  if (led_path && !(g_led_log = fopen(led_path, "w"))) die("cannot open --led-log file");
  if (adc_path && !(g_adc_log = fopen(adc_path, "w"))) die("cannot open --adc-log file");

  avr_irq_register_notify(avr_io_getirq(g_avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_OUT_TRIGGER),
                          on_adc_trigger, NULL);
  avr_irq_register_notify(avr_io_getirq(g_avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 7), on_led, NULL);
  avr_irq_t *uart_in = avr_io_getirq(g_avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
  avr_irq_register_notify(avr_io_getirq(g_avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                          on_uart_out, NULL);
  avr_irq_register_notify(avr_io_getirq(g_avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
                          on_xon, NULL);
  avr_irq_register_notify(avr_io_getirq(g_avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
                          on_xoff, NULL);

  g_outq = malloc(OUTQ_SIZE);
  g_inq = malloc(INQ_SIZE);
  if (!g_outq || !g_inq) die("out of memory");

  int slave = -1;
  if (openpty(&g_master, &slave, NULL, NULL, NULL) != 0) die("openpty failed");
  struct termios tio;
  tcgetattr(slave, &tio);
  cfmakeraw(&tio);
  tcsetattr(slave, TCSANOW, &tio);
  const char *name = ttyname(slave);
  if (!name) die("ttyname failed");
  fcntl(g_master, F_SETFL, fcntl(g_master, F_GETFL) | O_NONBLOCK);
  g_inotify = inotify_init1(IN_NONBLOCK | IN_CLOEXEC);
  if (g_inotify >= 0 && inotify_add_watch(g_inotify, name, IN_OPEN) < 0) {
    close(g_inotify);
    g_inotify = -1;
  }
  if (g_inotify < 0 && reset_on_open)
    fprintf(stderr, "gf_sim: inotify unavailable; a quick close+reopen may miss its reset\n");
  fprintf(out, "PTY %s\n", name);
  fflush(out);
  close(slave);  // from now on POLLHUP on the master means "no host has the pty open"

  const char *reason = "signal";
  int status = 0;
  double wall_start = now_s();
  double pace_wall0 = wall_start;  // pacing anchor: wall time <-> simulated cycles
  uint64_t cycles0 = sim_cycles();
  uint64_t pace_cycles0 = cycles0;
  uint64_t duration_cycles = duration_s > 0 ? (uint64_t)(duration_s * F_CPU_HZ) : 0;
  uint64_t unplug_cycles = disconnect_at_s > 0 ? (uint64_t)(disconnect_at_s * F_CPU_HZ) : 0;
  int unplugged = 0;
  unsigned long slices = 0;
  double last_flush = wall_start;
  while (!g_stop_signal) {
    if (!g_connected && !run_unconnected) {
      // nobody listens: hold simulated time (saves CPU; the host's open resets the MCU anyway)
      bridge_service(reset_on_open, 20);
      if (g_unplug_signal) {
        reason = "disconnected";
        unplugged = 1;
        break;
      }
      if (getppid() != parent) {
        reason = "parent exited";
        break;
      }
      pace_wall0 = now_s();
      pace_cycles0 = sim_cycles();
      continue;
    }
    uint64_t target = sim_cycles() + slice_cycles;
    feed_input(uart_in);
    int state = cpu_Running;
    while (sim_cycles() < target) {
      state = avr_run(g_avr);
      if (state == cpu_Done || state == cpu_Crashed) break;
    }
    if (state == cpu_Done || state == cpu_Crashed) {
      reason = state == cpu_Crashed ? "firmware crashed" : "firmware stopped";
      status = 1;
      break;
    }
    bridge_service(reset_on_open, 0);
    // back-pressure: do not run ahead of a host that does not read
    while (g_connected && outq_len() > OUTQ_HIGH && !g_stop_signal) bridge_service(0, 20);
    if (duration_cycles && sim_cycles() - cycles0 >= duration_cycles) {
      reason = "duration";
      break;
    }
    if (stall_at_s >= 0 && stall_s > 0 && sim_s() >= stall_at_s) {
      // the whole board hangs for stall_s of wall time, then runs on (nothing is lost)
      stall_at_s = -1;
      double end = now_s() + stall_s;
      while (!g_stop_signal && !g_unplug_signal && now_s() < end) {
        struct timespec ts = {0, 10 * 1000 * 1000};
        nanosleep(&ts, NULL);
      }
      pace_wall0 = now_s();
      pace_cycles0 = sim_cycles();
    }
    if (g_unplug_signal || (unplug_cycles && sim_cycles() - cycles0 >= unplug_cycles)) {
      reason = "disconnected";  // the cable is pulled: the pty goes away at once
      unplugged = 1;
      break;
    }
    if (speed > 0) {
      double ahead = (double)(sim_cycles() - pace_cycles0) / F_CPU_HZ / speed -
                     (now_s() - pace_wall0);
      if (ahead > 0.002) {
        struct timespec ts = {(time_t)ahead, (long)((ahead - (time_t)ahead) * 1e9)};
        nanosleep(&ts, NULL);
      } else if (ahead < -0.5) {
        // fell far behind (slow machine or a host that stalled us): do not race to catch up
        pace_wall0 = now_s();
        pace_cycles0 = sim_cycles();
      }
    }
    if ((++slices & 63) == 0) {
      if (getppid() != parent) {
        reason = "parent exited";
        break;
      }
      double now = now_s();
      if (now - last_flush > 0.1) {
        last_flush = now;
        if (g_adc_log) fflush(g_adc_log);
      }
    }
  }
  // flush what the host has not taken yet (best effort, bounded), unless unplugged
  for (int i = 0; i < 10 && !unplugged && g_connected && outq_len(); i++) bridge_service(0, 10);
  if (g_adc_log) fclose(g_adc_log);
  if (g_led_log) fclose(g_led_log);
  fprintf(stderr,
          "gf_sim: stopped (%s) at %.6f s simulated after %.3f s wall; %llu opens; uart out %llu "
          "B (%llu corrupted), in %llu B, discarded %llu B out and %llu B in during boot\n",
          reason, sim_s(), now_s() - wall_start, (unsigned long long)g_opens,
          (unsigned long long)g_bytes_out, (unsigned long long)g_bytes_corrupted,
          (unsigned long long)g_bytes_in, (unsigned long long)g_bytes_discarded,
          (unsigned long long)g_bytes_boot_dropped);
  close(g_master);
  fclose(out);
  return status;
}
