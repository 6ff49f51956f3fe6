# Builds the UNO firmware with Debian's gcc-avr + avr-libc + arduino-core-avr (what CI uses;
# PlatformIO cannot download its toolchain here). Same sources as platformio.ini's `uno` env.
#   make            -> build/gripforce.elf, build/gripforce.hex
#   make size       -> flash / RAM use
#   make clean
ARDUINO_AVR ?= /usr/share/arduino/hardware/arduino/avr
CORE_DIR    := $(ARDUINO_AVR)/cores/arduino
VARIANT_DIR := $(ARDUINO_AVR)/variants/standard
BUILD       := build
MCU         := atmega328p
F_CPU       := 16000000L
BAUD        ?= 115200

CC      := avr-gcc
CXX     := avr-g++
AR      := avr-ar
OBJCOPY := avr-objcopy
SIZE    := avr-size

# -DDECIMAL_DIG: gcc-avr 5.4's float.h defines DECIMAL_DIG for C only; WString.cpp needs it.
DEFS     := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DARDUINO=10807 -DARDUINO_AVR_UNO -DARDUINO_ARCH_AVR \
            -DDECIMAL_DIG=__DECIMAL_DIG__ -DGF_BAUD=$(BAUD)UL
INCLUDES := -I$(CORE_DIR) -I$(VARIANT_DIR) -Isrc
COMMON   := -g -Os -Wall -Wextra -ffunction-sections -fdata-sections -MMD
CFLAGS   := $(COMMON) -std=gnu11 $(DEFS) $(INCLUDES)
CXXFLAGS := $(COMMON) -std=gnu++11 -fpermissive -fno-exceptions -fno-threadsafe-statics \
            -Wno-error=narrowing $(DEFS) $(INCLUDES)
CORE_WARN := -w
LDFLAGS  := -mmcu=$(MCU) -Os -Wl,--gc-sections

CORE_C   := $(wildcard $(CORE_DIR)/*.c)
CORE_CPP := $(wildcard $(CORE_DIR)/*.cpp)
CORE_S   := $(wildcard $(CORE_DIR)/*.S)
CORE_OBJ := $(patsubst $(CORE_DIR)/%,$(BUILD)/core/%.o,$(CORE_C) $(CORE_CPP) $(CORE_S))
APP_SRC  := $(wildcard src/*.cpp)
APP_OBJ  := $(patsubst src/%,$(BUILD)/app/%.o,$(APP_SRC))

ELF := $(BUILD)/gripforce.elf
HEX := $(BUILD)/gripforce.hex

.PHONY: all clean size

all: $(ELF) $(HEX)

$(BUILD)/core/%.c.o: $(CORE_DIR)/%.c
	@mkdir -p $(dir $@)
	$(CC) -c $(CFLAGS) $(CORE_WARN) $< -o $@

$(BUILD)/core/%.cpp.o: $(CORE_DIR)/%.cpp
	@mkdir -p $(dir $@)
	$(CXX) -c $(CXXFLAGS) $(CORE_WARN) $< -o $@

$(BUILD)/core/%.S.o: $(CORE_DIR)/%.S
	@mkdir -p $(dir $@)
	$(CC) -c -x assembler-with-cpp $(DEFS) $(INCLUDES) $< -o $@

$(BUILD)/core.a: $(CORE_OBJ)
	rm -f $@
	$(AR) rcs $@ $^

$(BUILD)/app/%.cpp.o: src/%.cpp
	@mkdir -p $(dir $@)
	$(CXX) -c $(CXXFLAGS) $< -o $@

$(ELF): $(APP_OBJ) $(BUILD)/core.a
	$(CXX) $(LDFLAGS) -o $@ $(APP_OBJ) $(BUILD)/core.a -lm

$(HEX): $(ELF)
	$(OBJCOPY) -O ihex -R .eeprom $< $@

size: $(ELF)
	@$(SIZE) -C --mcu=$(MCU) $(ELF)

clean:
	rm -rf $(BUILD)

-include $(CORE_OBJ:.o=.d) $(APP_OBJ:.o=.d)
