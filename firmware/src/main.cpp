// gripforce bench rig firmware for the Arduino UNO (ATmega328P, 16 MHz).
//
// Wire protocol: docs/PROTOCOL.md (version 2). Sampling runs entirely in interrupts:
//   TIMER1_COMPA (CTC, prescaler 64 -> 4 us per count): one tick per sample. Timestamps the
//     tick, switches the sync LED (on at sample 0, off at the first tick >= start + led_ms;
//     in the coded mode also dark during the marks of the session's schedule), starts the A0
//     conversion.
//   ADC: stores A0 and starts A1; stores A1 and pushes the finished sample into the ring.
// loop() only turns ring entries into frames (Serial.write) and parses command lines; it sleeps
// (idle mode: timers, ADC and UART keep running) when there is nothing to do.
//
// Timestamps: the first tick of a stream is stamped with micros(); tick n is stamped
// t0 + n * period_us. Timer1 runs from the same crystal as micros() and its compare match is
// exactly periodic in hardware, so this is the true tick time without micros()'s 4 us
// quantisation and without interrupt-latency jitter (the conversion itself starts a few
// cycles after the tick, see firmware/README.md for the measured latency).

#include <Arduino.h>
#include <avr/pgmspace.h>
#include <avr/sleep.h>
#include <util/atomic.h>
#include <util/crc16.h>

#include "config.h"

namespace {

// ---------------------------------------------------------------- protocol constants
constexpr uint8_t kSync0 = 0xA5;
constexpr uint8_t kSync1 = 0x5A;
enum FrameType : uint8_t { kSample = 1, kReply = 2, kError = 3, kHello = 4 };
enum ErrorCode : uint8_t {
  kUnknownCommand = 1,
  kBadArgument = 2,
  kOverflow = 3,
  kLineTooLong = 4,
  kBusy = 5,
};

constexpr uint8_t kRingMask = GF_RING_SIZE - 1;
static_assert((GF_RING_SIZE & kRingMask) == 0, "GF_RING_SIZE must be a power of two");
static_assert(GF_RING_SIZE <= 128, "ring indices are uint8_t");

struct Entry {
  uint16_t seq;
  uint32_t t_us;
  uint16_t adc0;
  uint16_t adc1;
  uint8_t flags;
};

// ---------------------------------------------------------------- state shared with ISRs
volatile Entry g_ring[GF_RING_SIZE];
volatile uint8_t g_head = 0;  // written by the ADC ISR
volatile uint8_t g_tail = 0;  // written by loop()

// Sample being converted (owned by the ISRs while g_adc_phase != 0).
Entry g_pending;
volatile uint8_t g_adc_phase = 0;  // 0 idle, 1 converting A0, 2 converting A1

uint32_t g_tick_n = 0;       // ticks since start (ISR only while streaming)
uint32_t g_led_off_n = 0;    // tick index at which the LED goes off (set before start)
// Coded sync: the next dark mark [g_mark_start_n, g_mark_end_n) in ticks. Set by loop()
// (next_mark()) while the ISR is outside a mark; kNoMark when there is none.
constexpr uint32_t kNoMark = 0xFFFFFFFFUL;
volatile uint32_t g_mark_start_n = kNoMark;
volatile uint32_t g_mark_end_n = kNoMark;
volatile uint8_t g_mark_done = 0;  // set by the ISR at a mark's end: loop() plans the next
uint32_t g_t0_us = 0;        // micros() at tick 0
uint32_t g_t_tick_us = 0;    // timestamp of the current tick
uint32_t g_period_us = 10000;
volatile uint8_t g_led_on = 0;
volatile uint8_t g_overflow_flag = 0;     // set on a drop, put into the next stored sample
volatile uint32_t g_dropped_total = 0;    // samples dropped in this stream
volatile uint16_t g_dropped_unreported = 0;

// ---------------------------------------------------------------- loop() state
bool g_streaming = false;
uint16_t g_rate_hz = GF_DEFAULT_RATE_HZ;
uint16_t g_period_ticks = 2500;
uint32_t g_led_ms = GF_DEFAULT_LED_MS;  // default for the next start
uint32_t g_stream_led_ms = GF_DEFAULT_LED_MS;
// Coded sync schedule state (docs/PROTOCOL.md, dataset/synccode.py): xorshift32 state and
// the end of the last planned mark (ms after tick 0).
bool g_coded = false;
uint32_t g_session_id = 0;
uint32_t g_code_x = 0;
uint32_t g_code_pos_ms = 0;
uint32_t g_sent = 0;  // sample frames sent in this stream
uint32_t g_last_overflow_report_ms = 0;
bool g_overflow_reported = false;

char g_line[GF_MAX_LINE];
uint8_t g_line_len = 0;
bool g_line_too_long = false;

char g_build[20];  // ISO 8601 build time, e.g. 2026-12-14T03:00:00

inline void led_on() { GF_LED_PORT |= _BV(GF_LED_BIT); }
inline void led_off() { GF_LED_PORT &= ~_BV(GF_LED_BIT); }

inline void adc_start(uint8_t channel) {
  ADMUX = _BV(REFS0) | channel;  // AVcc reference, right adjusted
  ADCSRA |= _BV(ADSC);
}

}  // namespace

// ---------------------------------------------------------------- interrupts
ISR(TIMER1_COMPA_vect) {
  uint32_t n = g_tick_n;
  if (n == 0) {
    g_t0_us = micros();
    g_t_tick_us = g_t0_us;
    led_on();
    g_led_on = 1;
  } else {
    g_t_tick_us += g_period_us;
  }
  if (n == g_mark_start_n) {
    led_off();
    g_led_on = 0;
  } else if (n == g_mark_end_n) {
    led_on();
    g_led_on = 1;
    g_mark_done = 1;
  }
  if (n == g_led_off_n) {
    led_off();
    g_led_on = 0;
  }
  if (g_adc_phase == 0) {
    adc_start(0);
    g_adc_phase = 1;
    g_pending.seq = static_cast<uint16_t>(n);
    g_pending.t_us = g_t_tick_us;
    g_pending.flags = g_led_on;
  } else {
    // The previous sample is still converting (cannot happen at <= 1000 Hz): count it as lost.
    g_dropped_total++;
    g_dropped_unreported++;
    g_overflow_flag = 1;
  }
  g_tick_n = n + 1;
}

ISR(ADC_vect) {
  uint16_t value = ADC;
  if (g_adc_phase == 1) {
    g_pending.adc0 = value;
    adc_start(1);
    g_adc_phase = 2;
    return;
  }
  if (g_adc_phase != 2) return;
  g_pending.adc1 = value;
  g_adc_phase = 0;
  uint8_t head = g_head;
  uint8_t next = (head + 1) & kRingMask;
  if (next == g_tail) {
    g_dropped_total++;
    g_dropped_unreported++;
    g_overflow_flag = 1;
    return;
  }
  volatile Entry& e = g_ring[head];
  e.seq = g_pending.seq;
  e.t_us = g_pending.t_us;
  e.adc0 = g_pending.adc0;
  e.adc1 = value;
  e.flags = g_pending.flags | (g_overflow_flag ? 2 : 0);
  g_overflow_flag = 0;
  g_head = next;
}

namespace {

// ---------------------------------------------------------------- frames
void send_frame(uint8_t type, const uint8_t* payload, uint8_t len) {
  uint8_t hdr[4] = {kSync0, kSync1, type, len};
  uint16_t crc = 0xFFFF;
  crc = _crc_xmodem_update(crc, type);
  crc = _crc_xmodem_update(crc, len);
  for (uint8_t i = 0; i < len; i++) crc = _crc_xmodem_update(crc, payload[i]);
  uint8_t tail[2] = {static_cast<uint8_t>(crc), static_cast<uint8_t>(crc >> 8)};
  Serial.write(hdr, 4);
  if (len) Serial.write(payload, len);
  Serial.write(tail, 2);
}

void send_sample(const Entry& e) {
  uint8_t p[11] = {
      static_cast<uint8_t>(e.seq),         static_cast<uint8_t>(e.seq >> 8),
      static_cast<uint8_t>(e.t_us),        static_cast<uint8_t>(e.t_us >> 8),
      static_cast<uint8_t>(e.t_us >> 16),  static_cast<uint8_t>(e.t_us >> 24),
      static_cast<uint8_t>(e.adc0),        static_cast<uint8_t>(e.adc0 >> 8),
      static_cast<uint8_t>(e.adc1),        static_cast<uint8_t>(e.adc1 >> 8),
      e.flags,
  };
  send_frame(kSample, p, sizeof p);
}

// A small text builder (no printf: keeps flash small and the ISR-free path simple).
struct Text {
  char buf[160];
  uint8_t len = 0;
  Text& s(const char* str) {
    while (*str && len < sizeof buf - 1) buf[len++] = *str++;
    buf[len] = 0;
    return *this;
  }
  Text& u(uint32_t v) {
    char tmp[11];
    ultoa(v, tmp, 10);
    return s(tmp);
  }
  // Progmem string (PSTR): keeps literals out of the 2 KB RAM.
  Text& p(PGM_P str) {
    char c;
    while ((c = pgm_read_byte(str++)) && len < sizeof buf - 1) buf[len++] = c;
    buf[len] = 0;
    return *this;
  }
  Text& kv(PGM_P key, uint32_t v) { return s(" ").p(key).s("=").u(v); }
};

void send_text(uint8_t type, const Text& t) {
  send_frame(type, reinterpret_cast<const uint8_t*>(t.buf), t.len);
}

void send_error(uint8_t code, PGM_P msg, const char* detail = nullptr) {
  uint8_t p[80];
  p[0] = code;
  uint8_t n = 1;
  char c;
  while ((c = pgm_read_byte(msg++)) && n < sizeof p) p[n++] = c;
  if (detail) {
    while (*detail && n < sizeof p) p[n++] = *detail++;
  }
  send_frame(kError, p, n);
}

void build_identity(Text& t) {
  t.p(PSTR("gripforce fw=")).s(GF_FW_VERSION);
  t.kv(PSTR("proto"), GF_PROTOCOL_VERSION).kv(PSTR("rate_hz"), g_rate_hz).kv(PSTR("led_ms"), g_led_ms);
  t.kv(PSTR("led_pin"), GF_LED_PIN).kv(PSTR("baud"), GF_BAUD).kv(PSTR("adc_bits"), 10);
  t.kv(PSTR("period_us"), static_cast<uint32_t>(g_period_ticks) * 4).kv(PSTR("ring"), GF_RING_SIZE);
  t.p(PSTR(" build=")).s(g_build);
}

void make_build_string() {
#ifdef GF_BUILD_DATE
  strncpy(g_build, GF_BUILD_DATE, sizeof g_build - 1);
#else
  // __DATE__ is "Mmm dd yyyy", __TIME__ is "hh:mm:ss".
  static const char months[] PROGMEM = "JanFebMarAprMayJunJulAugSepOctNovDec";
  const char* d = __DATE__;
  uint8_t month = 1;
  for (uint8_t i = 0; i < 12; i++) {
    if (strncmp_P(d, months + 3 * i, 3) == 0) month = i + 1;
  }
  char* o = g_build;
  memcpy(o, d + 7, 4);
  o += 4;
  *o++ = '-';
  *o++ = '0' + month / 10;
  *o++ = '0' + month % 10;
  *o++ = '-';
  *o++ = d[4] == ' ' ? '0' : d[4];
  *o++ = d[5];
  *o++ = 'T';
  memcpy(o, __TIME__, 8);
  o += 8;
  *o = 0;
#endif
}

// ---------------------------------------------------------------- sampling control
void set_rate(uint16_t hz) {
  g_rate_hz = hz;
  g_period_ticks = static_cast<uint16_t>((250000UL + hz / 2) / hz);
}

uint32_t ceil_ticks(uint32_t ms) {
  uint64_t us = static_cast<uint64_t>(ms) * 1000;
  return static_cast<uint32_t>((us + g_period_us - 1) / g_period_us);
}

// Plans the next mark of the coded schedule (the same arithmetic as
// dataset/synccode.py:mark_schedule_ticks); kNoMark once the schedule reaches the LED's end.
void next_mark(uint32_t* start_n, uint32_t* end_n) {
  *start_n = kNoMark;
  *end_n = kNoMark;
  if (!g_coded || g_code_pos_ms == kNoMark) return;
  uint32_t x = g_code_x;
  x ^= x << 13;
  x ^= x >> 17;
  x ^= x << 5;
  g_code_x = x;
  static const uint8_t kMarkMs[4] = {GF_MARK_MS_0, GF_MARK_MS_1, GF_MARK_MS_2, GF_MARK_MS_3};
  uint32_t start_ms = g_code_pos_ms + GF_GAP_MIN_MS + x % GF_GAP_SPAN_MS;
  uint32_t end_ms = start_ms + kMarkMs[x >> 30];
  uint32_t a = ceil_ticks(start_ms);
  uint32_t b = ceil_ticks(end_ms);
  if (b < a + GF_MIN_MARK_TICKS) b = a + GF_MIN_MARK_TICKS;
  uint32_t guard = ceil_ticks(GF_END_GUARD_MS);
  // start_ms stays below 2^32 for any led_ms <= 86400000 (ms), so no overflow above.
  if (static_cast<uint64_t>(b) + guard > g_led_off_n) {
    g_code_pos_ms = kNoMark;
    return;
  }
  g_code_pos_ms = end_ms;
  *start_n = a;
  *end_n = b;
}

void plan_next_mark() {
  uint32_t a, b;
  next_mark(&a, &b);
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    g_mark_start_n = a;
    g_mark_end_n = b;
    g_mark_done = 0;
  }
}

void timer_start() {
  g_period_us = static_cast<uint32_t>(g_period_ticks) * 4;
  uint64_t led_us = static_cast<uint64_t>(g_stream_led_ms) * 1000;
  g_led_off_n = static_cast<uint32_t>((led_us + g_period_us - 1) / g_period_us);
  g_code_x = g_session_id ? g_session_id : GF_ZERO_SEED;
  g_code_pos_ms = GF_LEAD_MS;
  plan_next_mark();  // kNoMark in the pulse mode
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    g_tick_n = 0;
    g_head = 0;
    g_tail = 0;
    g_overflow_flag = 0;
    g_dropped_total = 0;
    g_dropped_unreported = 0;
    TCCR1A = 0;
    TCCR1B = 0;
    TCNT1 = 0;
    OCR1A = g_period_ticks - 1;
    TIFR1 = _BV(OCF1A);
    TIMSK1 = _BV(OCIE1A);
    TCCR1B = _BV(WGM12) | _BV(CS11) | _BV(CS10);  // CTC, clk/64
  }
}

void timer_stop() {
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    TCCR1B = 0;
    TIMSK1 = 0;
    TIFR1 = _BV(OCF1A);
  }
  while (g_adc_phase != 0) {
  }  // the last conversion finishes within ~220 us
  led_off();
  g_led_on = 0;
  g_mark_start_n = kNoMark;
  g_mark_end_n = kNoMark;
  g_mark_done = 0;
}

bool drain_one() {
  uint8_t tail = g_tail;
  if (tail == g_head) return false;
  Entry e;
  volatile Entry& r = g_ring[tail];
  e.seq = r.seq;
  e.t_us = r.t_us;
  e.adc0 = r.adc0;
  e.adc1 = r.adc1;
  e.flags = r.flags;
  g_tail = (tail + 1) & kRingMask;
  send_sample(e);
  g_sent++;
  return true;
}

void report_overflow(bool force) {
  uint16_t dropped;
  uint32_t total;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    dropped = g_dropped_unreported;
    total = g_dropped_total;
  }
  if (dropped == 0) return;
  uint32_t now = millis();
  if (!force && g_overflow_reported && now - g_last_overflow_report_ms < GF_OVERFLOW_REPORT_MS) {
    return;
  }
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { g_dropped_unreported -= dropped; }
  g_last_overflow_report_ms = now;
  g_overflow_reported = true;
  Text t;
  t.p(PSTR("overflow")).kv(PSTR("dropped"), dropped).kv(PSTR("total"), total);
  uint8_t p[64];
  p[0] = kOverflow;
  memcpy(p + 1, t.buf, t.len);
  send_frame(kError, p, t.len + 1);
}

// ---------------------------------------------------------------- commands
// Parses a decimal number of at most 9 digits; false on anything else or > limit.
bool parse_u32(const char* s, uint32_t lo, uint32_t hi, uint32_t* out) {
  if (!s || !*s) return false;
  uint32_t v = 0;  // at most 9 digits, so no overflow; every limit here is < 10^9
  uint8_t digits = 0;
  for (; *s; s++) {
    if (*s < '0' || *s > '9' || ++digits > 9) return false;
    v = v * 10 + static_cast<uint8_t>(*s - '0');
  }
  if (v < lo || v > hi) return false;
  *out = v;
  return true;
}

// Parses a 32-bit session id: 1..10 decimal digits, at most 4294967295.
bool parse_id(const char* s, uint32_t* out) {
  if (!s || !*s) return false;
  uint64_t v = 0;
  uint8_t digits = 0;
  for (; *s; s++) {
    if (*s < '0' || *s > '9' || ++digits > 10) return false;
    v = v * 10 + static_cast<uint8_t>(*s - '0');
  }
  if (v > 0xFFFFFFFFULL) return false;
  *out = static_cast<uint32_t>(v);
  return true;
}

void cmd_start(uint8_t argc, char** argv) {
  uint32_t led_ms = g_led_ms;
  uint32_t session_id = 0;
  if (argc > 3 || (argc >= 2 && !parse_u32(argv[1], 1, GF_MAX_LED_MS, &led_ms)) ||
      (argc == 3 && !parse_id(argv[2], &session_id))) {
    return send_error(kBadArgument,
                      PSTR("bad argument: start [led_ms [session_id]], led_ms 1..86400000, "
                           "session_id 0..4294967295"));
  }
  if (g_streaming) return send_error(kBusy, PSTR("busy: already streaming, send stop first"));
  g_stream_led_ms = led_ms;
  g_coded = argc == 3;
  g_session_id = session_id;
  g_sent = 0;
  g_overflow_reported = false;
  Text t;
  t.p(PSTR("ok start")).kv(PSTR("rate_hz"), g_rate_hz).kv(PSTR("led_ms"), led_ms);
  t.kv(PSTR("period_us"), static_cast<uint32_t>(g_period_ticks) * 4);
  if (g_coded) {
    t.p(PSTR(" sync=coded")).kv(PSTR("session_id"), session_id);
  } else {
    t.p(PSTR(" sync=pulse"));
  }
  send_text(kReply, t);  // the reply goes out before the first sample frame
  g_streaming = true;
  timer_start();
}

void cmd_stop(uint8_t argc) {
  if (argc != 1) return send_error(kBadArgument, PSTR("bad argument: stop takes no argument"));
  uint32_t samples = 0;
  uint32_t overflows = 0;
  if (g_streaming) {
    timer_stop();
    while (drain_one()) {
    }
    report_overflow(false);
    samples = g_sent;
    overflows = g_dropped_total;
    g_streaming = false;
  }
  Text t;
  t.p(PSTR("ok stop")).kv(PSTR("samples"), samples).kv(PSTR("overflows"), overflows);
  send_text(kReply, t);
}

void cmd_rate(uint8_t argc, char** argv) {
  uint32_t hz;
  if (argc != 2 || !parse_u32(argv[1], GF_MIN_RATE_HZ, GF_MAX_RATE_HZ, &hz)) {
    return send_error(kBadArgument, PSTR("bad argument: rate <hz>, hz 10..1000"));
  }
  if (g_streaming) return send_error(kBusy, PSTR("busy: rate only while stopped, send stop first"));
  set_rate(static_cast<uint16_t>(hz));
  Text t;
  t.p(PSTR("ok")).kv(PSTR("rate_hz"), g_rate_hz).kv(PSTR("period_us"), static_cast<uint32_t>(g_period_ticks) * 4);
  send_text(kReply, t);
}

void cmd_led(uint8_t argc, char** argv) {
  uint32_t ms;
  if (argc != 2 || !parse_u32(argv[1], 1, GF_MAX_LED_MS, &ms)) {
    return send_error(kBadArgument, PSTR("bad argument: led <ms>, ms 1..86400000"));
  }
  g_led_ms = ms;
  Text t;
  t.p(PSTR("ok")).kv(PSTR("led_ms"), g_led_ms);
  send_text(kReply, t);
}

void execute(char* line) {
  char* argv[4];
  uint8_t argc = 0;
  char* p = line;
  while (*p) {
    while (*p == ' ' || *p == '\t') *p++ = 0;
    if (!*p) break;
    if (argc == 4) return send_error(kBadArgument, PSTR("bad argument: too many words"));
    argv[argc++] = p;
    while (*p && *p != ' ' && *p != '\t') p++;
  }
  if (argc == 0) return;  // blank lines are ignored (hosts send one to end a partial line)
  const char* c = argv[0];
  if (strcmp_P(c, PSTR("info")) == 0) {
    if (argc != 1) return send_error(kBadArgument, PSTR("bad argument: info takes no argument"));
    Text t;
    build_identity(t);
    return send_text(kReply, t);
  }
  if (strcmp_P(c, PSTR("start")) == 0) return cmd_start(argc, argv);
  if (strcmp_P(c, PSTR("stop")) == 0) return cmd_stop(argc);
  if (strcmp_P(c, PSTR("rate")) == 0) return cmd_rate(argc, argv);
  if (strcmp_P(c, PSTR("led")) == 0) return cmd_led(argc, argv);
  send_error(kUnknownCommand, PSTR("unknown command: "), c);
}

// Reads available input; executes at most one complete line per call.
void poll_commands() {
  while (Serial.available() > 0) {
    char ch = static_cast<char>(Serial.read());
    if (ch == '\r') continue;
    if (ch == '\n') {
      bool too_long = g_line_too_long;
      g_line[g_line_len] = 0;
      g_line_len = 0;
      g_line_too_long = false;
      if (too_long) {
        send_error(kLineTooLong, PSTR("line too long: at most 40 characters including newline"));
      } else {
        execute(g_line);
      }
      return;
    }
    if (g_line_len < GF_MAX_LINE - 1) {
      g_line[g_line_len++] = ch;
    } else {
      g_line_too_long = true;
    }
  }
}

}  // namespace

void setup() {
  GF_LED_DDR |= _BV(GF_LED_BIT);
  led_off();
  make_build_string();
  set_rate(GF_DEFAULT_RATE_HZ);
  DIDR0 = _BV(ADC0D) | _BV(ADC1D);
  ADMUX = _BV(REFS0);
  ADCSRA = _BV(ADEN) | _BV(ADPS2) | _BV(ADPS1) | _BV(ADPS0);  // 16 MHz / 128 = 125 kHz
  ADCSRA |= _BV(ADSC);  // the first conversion after enabling is the slow one: do it now
  while (ADCSRA & _BV(ADSC)) {
  }
  ADCSRA |= _BV(ADIF);
  ADCSRA |= _BV(ADIE);
  Serial.begin(GF_BAUD);
  Text t;
  build_identity(t);
  send_text(kHello, t);
  set_sleep_mode(SLEEP_MODE_IDLE);
}

void loop() {
  poll_commands();
  if (g_streaming) {
    if (g_mark_done) plan_next_mark();
    drain_one();
    report_overflow(false);
  }
  cli();
  if (g_tail == g_head && Serial.available() == 0) {
    sleep_enable();
    sei();
    sleep_cpu();
    sleep_disable();
  }
  sei();
}
