# Firmware-in-the-loop harnesses (C, libsimavr). `make` -> build/gf_sim, build/gf_uno and
# build/optiboot_atmega328.hex
#   gf_sim: runs the firmware ELF directly
#   gf_uno: a blank UNO with its bootloader, for flashing with avrdude
CC      ?= cc
PKGS    := simavr simavrparts
CFLAGS  ?= -O2 -g
CFLAGS  += -std=gnu11 -Wall -Wextra $(shell pkg-config --cflags $(PKGS))
# libsimavr needs libelf at link time (ELF loading); simavrparts is not used.
LDLIBS  := -lsimavr -lelf -lutil
BUILD   := build

# The UNO's bootloader: Optiboot 4.4 from Debian's arduino-core-avr, built from its source with
# the settings of its Makefile's `atmega328` target. Two more flags keep gcc-avr 5.4's code
# within the 512-byte boot section (500 bytes): without them it is 532 bytes, as is the
# optiboot_atmega328.hex Debian ships, which runs past the end of flash and has its version
# word at 0x7FFE on top of an instruction (gf_uno refuses such an image).
ARDUINO_AVR  ?= /usr/share/arduino/hardware/arduino/avr
OPTIBOOT_SRC := $(ARDUINO_AVR)/bootloaders/optiboot
OPTIBOOT_HEX := $(BUILD)/optiboot_atmega328.hex
OB_CFLAGS    := -g -Wall -Os -fno-inline-small-functions -fno-split-wide-types -mshort-calls \
                -fno-tree-scev-cprop -fno-move-loop-invariants -mmcu=atmega328p \
                -DF_CPU=16000000L -DLED_START_FLASHES=3 -DBAUD_RATE=115200
OB_LDFLAGS   := -Wl,--section-start=.text=0x7e00 -Wl,--section-start=.version=0x7ffe \
                -Wl,--relax -Wl,--gc-sections -nostartfiles -nostdlib

.PHONY: all clean

all: $(BUILD)/gf_sim $(BUILD)/gf_uno $(OPTIBOOT_HEX)

$(BUILD)/gf_sim: gf_sim.c gf_bridge.h Makefile
	@mkdir -p $(BUILD)
	$(CC) $(CFLAGS) -o $@ $< $(LDLIBS)

$(BUILD)/gf_uno: gf_uno.c gf_bridge.h Makefile
	@mkdir -p $(BUILD)
	$(CC) $(CFLAGS) '-DGF_OPTIBOOT_HEX="$(abspath $(OPTIBOOT_HEX))"' -o $@ $< $(LDLIBS)

$(OPTIBOOT_HEX): $(OPTIBOOT_SRC)/optiboot.c Makefile
	@mkdir -p $(BUILD)
	avr-gcc $(OB_CFLAGS) $(OB_LDFLAGS) -o $(BUILD)/optiboot_atmega328.elf $<
	avr-objcopy -j .text -j .data -j .version --set-section-flags .version=alloc,load \
	    -O ihex $(BUILD)/optiboot_atmega328.elf $@

clean:
	rm -rf $(BUILD)
