// gf_uno: a simulated Arduino UNO with its bootloader, on libsimavr 1.6, for flashing tests.
//
// An ATmega328P at 16 MHz with the fuses of a real UNO (low 0xFF, high 0xDE: BOOTRST set and a
// 512-byte boot section at 0x7E00; extended 0xFD) whose flash holds only the bootloader (by
// default Optiboot 4.4, the UNO's, built by the Makefile from Debian's arduino-core-avr): a
// blank board. avrdude reaches the bootloader over a pseudo-terminal bridged to UART0 and
// writes the application through it with SPM (simavr's self-programming module), as on a real
// board; after the upload the bootloader starts the application, which then talks on the same
// pty.
//
//   gf_uno [--bootloader HEX] [--mv MV0,MV1] [--speed X] [--linger S] [--duration S]
//          [--verbose]
//
// stdout: one line "PTY /dev/pts/N" (give that to avrdude, `rig flash --port`, `rig info`).
// stderr: one line per board event, "gf_uno: <event>", and a summary at exit:
//   "gf_uno: reset (power-on)"            harness start (MCUSR.PORF)
//   "gf_uno: reset (port opened)"         a host opened the pty (MCUSR.EXTRF, see below)
//   "gf_uno: application started (N bytes programmed)"   the bootloader jumped to 0x0000 with
//                                         a programmed flash; N = non-0xFF bytes below 0x7E00
//   "gf_uno: no application (blank flash)"               the same jump with an erased flash
//
// Reset: the UNO's USB bridge pulses RESET through a 100 nF capacitor when its DTR line goes
//   active, which host serial drivers do when they open the port (and avrdude does again,
//   explicitly, right after). A pseudo-terminal has no modem lines: avrdude's and pyserial's
//   DTR ioctls fail on it and reach nobody. The harness therefore resets the MCU when a host
//   opens the pty, the event a DTR pulse follows on a real board. It sees the open with
//   inotify (IN_OPEN on the slave), so a quick close + reopen is never missed. The reset is an
//   external one (EXTRF in MCUSR), which is what makes Optiboot stay in the bootloader; at
//   power-on (PORF) and after its own watchdog reset (WDRF) it starts the application at once.
// Inputs: the application's conversions of A0/A1 read constant millivolts (--mv, default
//   2500,1250), at 5 V references.
// Pacing: --speed 1 (default) real time, so the upload takes what it takes on a board; --speed X
//   X times real time; --speed 0 as fast as possible. Bytes from the host are fed to the UART
//   only while simavr's RX FIFO has room (XON/XOFF) and the receiver is on; output waits
//   while more than 4 KiB are queued for a host that does not read.
// While no host has the pty open, the board runs on for --linger simulated seconds (default 1:
//   time for the bootloader to start a freshly written application; its output is discarded,
//   as by a USB bridge nobody listens to), then simulated time stands still until the next
//   open, which resets the board anyway.
// Stops on SIGINT/SIGTERM, after --duration simulated seconds, when its parent exits, or when
//   the MCU crashes (exit status 1; 2 for bad arguments or an unreadable bootloader image).

#define _GNU_SOURCE
#include <ctype.h>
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
#include "avr_uart.h"
#include "sim_avr.h"

#ifndef GF_OPTIBOOT_HEX  // set by the Makefile: build/optiboot_atmega328.hex
#define GF_OPTIBOOT_HEX "optiboot_atmega328.hex"
#endif

#define F_CPU_HZ 16000000ULL
#define VREF_MV 5000
#define FLASH_SIZE 0x8000u
// the UNO's fuses (boards.txt: uno.bootloader.*_fuses)
#define LFUSE 0xFF
#define HFUSE 0xDE
#define EFUSE 0xFD
#define MCUSR_ADDR 0x54  // MCUSR, I/O 0x34
#define PORF_BIT 0
#define EXTRF_BIT 1
#define UCSR0B_ADDR 0xC1
#define RXEN0_BIT 4
#define OUTQ_SIZE (1u << 16)
#define OUTQ_HIGH 4096u
#define INQ_SIZE (1u << 16)

static volatile sig_atomic_t g_stop = 0;
static avr_t *g_avr;
static uint32_t g_boot_start;  // byte address of the boot section
static uint32_t g_mv[2] = {2500, 1250};

static int g_master = -1, g_inotify = -1, g_connected = 0;
static volatile int g_xoff = 0;
static uint8_t g_outq[OUTQ_SIZE], g_inq[INQ_SIZE];
static size_t g_out_head, g_out_tail, g_in_head, g_in_tail;
static uint64_t g_opens, g_bytes_out, g_bytes_in;
static int g_blank_reported;  // "no application" said since the last reset

static void on_signal(int sig) {
  (void)sig;
  g_stop = 1;
}

static void die(const char *msg) {
  fprintf(stderr, "gf_uno: %s\n", msg);
  exit(2);
}

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + ts.tv_nsec * 1e-9;
}

// ------------------------------------------------------------------ the board
// Boot section start from the high fuse: BOOTSZ1:0 (bits 2:1) 11 = 256 words ... 00 = 2048.
static uint32_t boot_start_from_hfuse(uint8_t hfuse) {
  uint32_t words = 256u << (3 - ((hfuse >> 1) & 3));
  return FLASH_SIZE - 2 * words;
}

static int hexval(const char *s, int n) {
  int v = 0;
  for (int i = 0; i < n; i++) {
    if (!isxdigit((unsigned char)s[i])) return -1;
    v = v * 16 + (isdigit((unsigned char)s[i]) ? s[i] - '0' : (tolower(s[i]) - 'a' + 10));
  }
  return v;
}

// Loads an Intel HEX image into flash; the data must lie in [lo, FLASH_SIZE) and no byte may be
// given twice (an image too big for the boot section overlaps its own version word). Exits on
// errors.
static void load_ihex(const char *path, uint32_t lo) {
  static uint8_t seen[FLASH_SIZE];
  FILE *f = fopen(path, "r");
  if (!f) {
    fprintf(stderr, "gf_uno: cannot open bootloader %s: %s\n", path, strerror(errno));
    exit(2);
  }
  char line[600];
  uint32_t base = 0, lineno = 0, loaded = 0;
  int eof = 0;
  while (!eof && fgets(line, sizeof line, f)) {
    lineno++;
    size_t len = strcspn(line, "\r\n");
    if (!len) continue;
    int n = len >= 11 && line[0] == ':' ? hexval(line + 1, 2) : -1;
    if (n < 0 || len != 11 + 2 * (size_t)n) goto bad;
    uint8_t sum = 0, rec[5 + 255];
    for (int i = 0; i < n + 5; i++) {
      int b = hexval(line + 1 + 2 * i, 2);
      if (b < 0) goto bad;
      rec[i] = (uint8_t)b;
      sum = (uint8_t)(sum + b);
    }
    if (sum) goto bad;
    uint32_t addr = base + ((uint32_t)rec[1] << 8 | rec[2]);
    switch (rec[3]) {
      case 0:
        if (addr < lo || addr + (uint32_t)n > FLASH_SIZE) {
          fprintf(stderr, "gf_uno: %s:%u: data at 0x%04x is outside the boot section "
                  "0x%04x-0x%04x\n", path, lineno, addr, lo, FLASH_SIZE - 1);
          exit(2);
        }
        for (int i = 0; i < n; i++) {
          if (seen[addr + i]++) {
            fprintf(stderr, "gf_uno: %s:%u: byte 0x%04x is given twice (the image is too big "
                    "for its section)\n", path, lineno, addr + i);
            exit(2);
          }
          g_avr->flash[addr + i] = rec[4 + i];
        }
        loaded += (uint32_t)n;
        break;
      case 1: eof = 1; break;
      case 2: base = ((uint32_t)rec[4] << 8 | rec[5]) << 4; break;
      case 4: base = ((uint32_t)rec[4] << 8 | rec[5]) << 16; break;
      default: break;  // 3, 5: start addresses (the reset vector decides)
    }
  }
  fclose(f);
  if (!loaded) die("bootloader image holds no data");
  return;
bad:
  fprintf(stderr, "gf_uno: %s:%u: not a valid Intel HEX record\n", path, lineno);
  exit(2);
}

static uint32_t programmed_bytes(void) {
  uint32_t n = 0;
  for (uint32_t a = 0; a < g_boot_start; a++) n += g_avr->flash[a] != 0xFF;
  return n;
}

// Resets the MCU with the given MCUSR flag (as the reset logic sets it), keeping cycle count.
static void board_reset(int mcusr_bit, const char *why) {
  uint64_t cycle = g_avr->cycle;
  avr_reset(g_avr);
  g_avr->cycle = cycle;
  g_avr->state = cpu_Running;
  g_avr->data[MCUSR_ADDR] |= (uint8_t)(1u << mcusr_bit);
  g_xoff = 0;
  g_blank_reported = 0;
  fprintf(stderr, "gf_uno: reset (%s)\n", why);
}

// The bootloader jumped to the application. An erased flash (0xFFFF words) runs on into the
// boot section, whose next start jumps back: say that once per reset, not every 2 ms.
static void report_app_start(void) {
  uint32_t n = programmed_bytes();
  if (n) {
    fprintf(stderr, "gf_uno: application started (%u bytes programmed)\n", n);
    g_blank_reported = 0;
  } else if (!g_blank_reported) {
    fprintf(stderr, "gf_uno: no application (blank flash)\n");
    g_blank_reported = 1;
  }
}

static void on_adc_trigger(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  union {
    avr_adc_mux_t mux;
    uint32_t v;
  } e = {.v = value};
  if (e.mux.kind != ADC_MUX_SINGLE || e.mux.src > 1) return;
  avr_raise_irq(avr_io_getirq(g_avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0 + e.mux.src),
                g_mv[e.mux.src]);
}

static void on_uart_out(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  size_t next = (g_out_head + 1) & (OUTQ_SIZE - 1);
  if (!g_connected || next == g_out_tail) return;  // nobody listens (or, never, queue full)
  g_outq[g_out_head] = (uint8_t)value;
  g_out_head = next;
}

// the UART hooks, the queue lengths, the pty-open watch and feed_input (shared with gf_sim.c)
#include "gf_bridge.h"

// ------------------------------------------------------------------ UART bridge
// Connection state, host -> input queue, output queue -> host; waits up to wait_ms in poll.
static void bridge_service(int wait_ms) {
  struct pollfd p = {.fd = g_master, .events = POLLIN};
  if (outq_len()) p.events |= POLLOUT;
  if (poll(&p, 1, wait_ms) < 0) return;
  int connected = !(p.revents & POLLHUP);
  if (opened_since_last_call()) {  // a host opened the port: DTR pulse -> external reset
    g_opens++;
    g_out_head = g_out_tail = g_in_head = g_in_tail = 0;
    g_connected = connected;
    board_reset(EXTRF_BIT, "port opened");
    return;
  }
  if (connected != g_connected) {
    g_connected = connected;
    g_out_head = g_out_tail = g_in_head = g_in_tail = 0;
    return;
  }
  if (!connected) return;
  if (p.revents & POLLIN) {
    uint8_t buf[512];
    size_t room = INQ_SIZE - 1 - inq_len();
    ssize_t n = read(g_master, buf, room < sizeof buf ? room : sizeof buf);
    for (ssize_t i = 0; i < n; i++) {
      g_inq[g_in_head] = buf[i];
      g_in_head = (g_in_head + 1) & (INQ_SIZE - 1);
    }
  }
  while (outq_len()) {
    size_t chunk = g_out_head >= g_out_tail ? g_out_head - g_out_tail : OUTQ_SIZE - g_out_tail;
    ssize_t n = write(g_master, g_outq + g_out_tail, chunk);
    if (n <= 0) break;
    g_bytes_out += (uint64_t)n;
    g_out_tail = (g_out_tail + (size_t)n) & (OUTQ_SIZE - 1);
  }
}

// ------------------------------------------------------------------ main
static void usage(void) {
  fprintf(stderr, "usage: gf_uno [--bootloader HEX] [--mv MV0,MV1] [--speed X] [--linger S] "
                  "[--duration S] [--verbose]\n");
  exit(2);
}

static double parse_num(const char *s) {
  char *end;
  double v = strtod(s, &end);
  if (end == s || *end || v < 0) usage();
  return v;
}

int main(int argc, char **argv) {
  const char *boot_hex = GF_OPTIBOOT_HEX;
  double speed = 1.0, linger_s = 1.0, duration_s = 0;
  int verbose = 0;
  for (int i = 1; i < argc; i++) {
    const char *a = argv[i], *val = i + 1 < argc ? argv[i + 1] : NULL;
    if (!strcmp(a, "--bootloader") && val) {
      boot_hex = argv[++i];
    } else if (!strcmp(a, "--mv") && val) {
      if (sscanf(argv[++i], "%u,%u", &g_mv[0], &g_mv[1]) != 2) usage();
    } else if (!strcmp(a, "--speed") && val) {
      speed = parse_num(argv[++i]);
    } else if (!strcmp(a, "--linger") && val) {
      linger_s = parse_num(argv[++i]);
    } else if (!strcmp(a, "--duration") && val) {
      duration_s = parse_num(argv[++i]);
    } else if (!strcmp(a, "--verbose")) {
      verbose = 1;
    } else {
      usage();
    }
  }
  uint64_t slice_cycles = (speed > 0 && speed <= 4 ? 1000 : 5000) * (F_CPU_HZ / 1000000ULL);

  pid_t parent = getppid();
  prctl(PR_SET_PDEATHSIG, SIGTERM);
  if (getppid() != parent) return 0;
  struct sigaction sa;
  memset(&sa, 0, sizeof sa);
  sa.sa_handler = on_signal;
  sigaction(SIGINT, &sa, NULL);
  sigaction(SIGTERM, &sa, NULL);
  sigaction(SIGHUP, &sa, NULL);
  signal(SIGPIPE, SIG_IGN);
  setvbuf(stderr, NULL, _IOLBF, 0);

  // libsimavr prints chatter on stdout; keep stdout for the PTY line only
  int out_fd = dup(STDOUT_FILENO);
  dup2(verbose ? STDERR_FILENO : open("/dev/null", O_WRONLY), STDOUT_FILENO);
  FILE *out = fdopen(out_fd, "w");

  g_avr = avr_make_mcu_by_name("atmega328p");
  if (!g_avr) die("simavr does not know atmega328p");
  avr_init(g_avr);  // flash erased to 0xFF: a blank chip
  g_avr->frequency = (uint32_t)F_CPU_HZ;
  g_avr->vcc = g_avr->avcc = g_avr->aref = VREF_MV;
  g_avr->log = verbose ? LOG_WARNING : 0;
  g_avr->sleep = sim_sleep_hook;
  g_avr->fuse[0] = LFUSE;
  g_avr->fuse[1] = HFUSE;
  g_avr->fuse[2] = EFUSE;
  g_boot_start = boot_start_from_hfuse(HFUSE);
  g_avr->reset_pc = (HFUSE & 1) ? 0 : g_boot_start;  // BOOTRST programmed (0): boot vector
  g_avr->codeend = g_avr->flashend;                  // the whole flash may hold code
  load_ihex(boot_hex, g_boot_start);

  uint32_t flags = 0;
  avr_ioctl(g_avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
  avr_irq_register_notify(avr_io_getirq(g_avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_OUT_TRIGGER),
                          on_adc_trigger, NULL);
  avr_irq_t *uart_in = avr_io_getirq(g_avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
  avr_irq_register_notify(avr_io_getirq(g_avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                          on_uart_out, NULL);
  avr_irq_register_notify(avr_io_getirq(g_avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
                          on_xon, NULL);
  avr_irq_register_notify(avr_io_getirq(g_avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
                          on_xoff, NULL);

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
  if (g_inotify < 0 || inotify_add_watch(g_inotify, name, IN_OPEN) < 0)
    die("inotify unavailable: cannot see a host open the port (the reset)");
  board_reset(PORF_BIT, "power-on");
  fprintf(out, "PTY %s\n", name);
  fflush(out);
  close(slave);  // from now on POLLHUP on the master means "no host has the pty open"

  const char *reason = "signal";
  int status = 0;
  double wall0 = now_s(), pace_wall0 = wall0;
  uint64_t pace_cycles0 = g_avr->cycle, unconnected_since = g_avr->cycle;
  uint64_t duration_cycles = (uint64_t)(duration_s * F_CPU_HZ);
  uint64_t linger_cycles = (uint64_t)(linger_s * F_CPU_HZ);
  int in_app = 0;  // PC below the boot section
  unsigned long slices = 0;
  while (!g_stop) {
    if (g_connected) {
      unconnected_since = g_avr->cycle;
    } else if (g_avr->cycle - unconnected_since >= linger_cycles) {
      bridge_service(20);  // nobody listens any more: hold simulated time
      if (getppid() != parent) {
        reason = "parent exited";
        break;
      }
      pace_wall0 = now_s();
      pace_cycles0 = g_avr->cycle;
      if (g_connected) unconnected_since = g_avr->cycle;
      continue;
    }
    uint64_t target = g_avr->cycle + slice_cycles;
    feed_input(uart_in);
    int state = cpu_Running;
    while (g_avr->cycle < target) {
      state = avr_run(g_avr);
      if (state == cpu_Done || state == cpu_Crashed) break;
      int app = g_avr->pc < g_boot_start;
      if (app != in_app) {
        in_app = app;
        if (app && g_avr->pc == 0) report_app_start();  // the bootloader's jump to 0x0000
      }
    }
    if (state == cpu_Done || state == cpu_Crashed) {
      reason = state == cpu_Crashed ? "crashed" : "stopped";
      status = 1;
      break;
    }
    bridge_service(0);
    while (g_connected && outq_len() > OUTQ_HIGH && !g_stop) bridge_service(20);
    if (duration_cycles && g_avr->cycle >= duration_cycles) {
      reason = "duration";
      break;
    }
    if (speed > 0) {
      double ahead = (double)(g_avr->cycle - pace_cycles0) / F_CPU_HZ / speed -
                     (now_s() - pace_wall0);
      if (ahead > 0.002) {
        struct timespec ts = {(time_t)ahead, (long)((ahead - (time_t)ahead) * 1e9)};
        nanosleep(&ts, NULL);
      } else if (ahead < -0.5) {  // fell far behind (busy machine): do not race to catch up
        pace_wall0 = now_s();
        pace_cycles0 = g_avr->cycle;
      }
    }
    if ((++slices & 63) == 0 && getppid() != parent) {
      reason = "parent exited";
      break;
    }
  }
  for (int i = 0; i < 10 && g_connected && outq_len(); i++) bridge_service(10);
  fprintf(stderr,
          "gf_uno: stopped (%s) at %.3f s simulated after %.3f s wall; %llu opens; uart out %llu "
          "B, in %llu B; %u bytes of application flash programmed\n",
          reason, (double)g_avr->cycle / F_CPU_HZ, now_s() - wall0, (unsigned long long)g_opens,
          (unsigned long long)g_bytes_out, (unsigned long long)g_bytes_in, programmed_bytes());
  close(g_master);
  fclose(out);
  return status;
}
