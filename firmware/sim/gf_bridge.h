// gf_bridge.h: the UART-to-pty bridge pieces that gf_sim.c and gf_uno.c share.
//
// Both harnesses are single C files built on their own; each includes this file once, after it
// has defined what the pieces work on:
//   OUTQ_SIZE, INQ_SIZE    sizes of the output and input byte queues (powers of two)
//   UCSR0B_ADDR, RXEN0_BIT the UART's control register and its receiver-enable bit
//   g_avr                  the simulated MCU
//   g_outq, g_out_head, g_out_tail, g_inq, g_in_head, g_in_tail  the two queues
//   g_xoff                 set while the UART cannot take another byte
//   g_inotify              IN_OPEN watch on the pty's slave path (-1: none)
//   g_bytes_in             bytes fed to the MCU so far
#ifndef GF_BRIDGE_H
#define GF_BRIDGE_H

static void on_xon(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)value;
  (void)param;
  g_xoff = 0;
}

static void on_xoff(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  g_xoff = value ? 1 : 0;
}

static void sim_sleep_hook(avr_t *avr, avr_cycle_count_t how_long) {
  (void)avr;
  (void)how_long;  // pacing is done in the main loop
}

static size_t outq_len(void) { return (g_out_head - g_out_tail) & (OUTQ_SIZE - 1); }
static size_t inq_len(void) { return (g_in_head - g_in_tail) & (INQ_SIZE - 1); }

static int opened_since_last_call(void) {
  if (g_inotify < 0) return 0;
  char buf[4096] __attribute__((aligned(__alignof__(struct inotify_event))));
  int opened = 0;
  ssize_t n;
  while ((n = read(g_inotify, buf, sizeof buf)) > 0) {
    for (char *p = buf; p < buf + n;) {
      struct inotify_event *e = (struct inotify_event *)p;
      if (e->mask & IN_OPEN) opened = 1;
      p += sizeof *e + e->len;
    }
  }
  return opened;
}

static void feed_input(avr_irq_t *uart_in) {
  if (!(g_avr->data[UCSR0B_ADDR] & (1 << RXEN0_BIT))) return;  // receiver off: keep queued
  while (inq_len() && !g_xoff) {
    uint8_t b = g_inq[g_in_tail];
    g_in_tail = (g_in_tail + 1) & (INQ_SIZE - 1);
    g_bytes_in++;
    avr_raise_irq(uart_in, b);
  }
}

#endif  // GF_BRIDGE_H
