// gripforce firmware: build-time configuration. Override with -D flags (Makefile / platformio.ini).
#pragma once

#define GF_FW_VERSION "1.0.0"
#define GF_PROTOCOL_VERSION 1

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
