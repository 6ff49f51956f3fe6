# Firmware-in-the-loop harness (C, libsimavr). `make` -> build/gf_sim
CC      ?= cc
PKGS    := simavr simavrparts
CFLAGS  ?= -O2 -g
CFLAGS  += -std=gnu11 -Wall -Wextra $(shell pkg-config --cflags $(PKGS))
# libsimavr needs libelf at link time (ELF loading); simavrparts is not used.
LDLIBS  := -lsimavr -lelf -lutil
BUILD   := build

.PHONY: all clean

all: $(BUILD)/gf_sim

$(BUILD)/gf_sim: gf_sim.c Makefile
	@mkdir -p $(BUILD)
	$(CC) $(CFLAGS) -o $@ $< $(LDLIBS)

clean:
	rm -rf $(BUILD)
