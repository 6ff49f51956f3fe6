// gripforce firmware: build-time configuration. Override with -D flags (Makefile / platformio.ini).
#pragma once

#define GF_FW_VERSION "1.1.0"
#define GF_PROTOCOL_VERSION 2

#ifndef GF_BAUD
#define GF_BAUD 115200UL
#endif

// Sync LED: D7 = PD7 (an external LED facing the camera; D13's on-board LED also blinks in the
// bootloader at every reset, which would put false edges into the video).
#define GF_LED_PIN 7
#define GF_LED_DDR DDRD
#define GF_LED_PORT PORTD
#define GF_LED_BIT 7

#define GF_DEFAULT_RATE_HZ 100
#define GF_MIN_RATE_HZ 10
#define GF_MAX_RATE_HZ 1000
#define GF_DEFAULT_LED_MS 100000UL
#define GF_MAX_LED_MS 86400000UL

// Sample ring buffer between the ADC interrupt and loop(); a power of two.
#ifndef GF_RING_SIZE
#define GF_RING_SIZE 32
#endif

// Longest command line including the '\n' terminator.
#define GF_MAX_LINE 40
// OVERFLOW error frames are sent at most this often.
#define GF_OVERFLOW_REPORT_MS 100

// Coded sync schedule (docs/PROTOCOL.md; the same constants as dataset/synccode.py).
#define GF_ZERO_SEED 0x9E3779B9UL
#define GF_LEAD_MS 2000UL
#define GF_GAP_MIN_MS 500UL
#define GF_GAP_SPAN_MS 1501UL
#define GF_MARK_MS_0 70
#define GF_MARK_MS_1 90
#define GF_MARK_MS_2 110
#define GF_MARK_MS_3 130
#define GF_MIN_MARK_TICKS 3UL
#define GF_END_GUARD_MS 500UL
