# LMUAV LED controller firmware (ATmega328P / Arduino Nano, 16 MHz) and its tests.
#   make            build build/lmuav_led.elf/.hex and check that flash and RAM fit
#   make test       host unit test of the protocol logic (gcc)
#   make sim        the simavr harness build/ws2812_sim
#   make check      all three
#   make flash PORT=/dev/ttyUSB0   upload with avrdude through the Nano's bootloader
MCU := atmega328p
F_CPU := 16000000UL
BUILD := build
CC_AVR := avr-gcc
CFLAGS_AVR := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -std=gnu11 -Wall -Wextra -Werror -ffunction-sections -fdata-sections -flto
LDFLAGS_AVR := -Wl,--gc-sections
# Flash less the 2 KiB Optiboot bootloader; RAM less 512 bytes kept free for the stack.
FLASH_LIMIT := 30720
RAM_LIMIT := 1536
PORT ?= /dev/ttyUSB0
UPLOAD_BAUD ?= 115200
SIMAVR_CFLAGS := $(shell pkg-config --cflags simavr 2>/dev/null || echo -I/usr/include/simavr)
SIMAVR_LIBS := $(shell pkg-config --libs simavr 2>/dev/null || echo -lsimavr) -lelf -lutil

SRC := src/main.c src/protocol.c

.PHONY: all test sim check size flash clean

all: $(BUILD)/lmuav_led.hex size

$(BUILD):
	mkdir -p $@

$(BUILD)/lmuav_led.elf: $(SRC) src/protocol.h | $(BUILD)
	$(CC_AVR) $(CFLAGS_AVR) $(LDFLAGS_AVR) -o $@ $(SRC)

$(BUILD)/lmuav_led.hex: $(BUILD)/lmuav_led.elf
	avr-objcopy -O ihex -R .eeprom $< $@

size: $(BUILD)/lmuav_led.elf
	@avr-size -A $< | awk -v fl=$(FLASH_LIMIT) -v rl=$(RAM_LIMIT) \
	  '$$1==".text"{t=$$2} $$1==".data"{d=$$2} $$1==".bss"{b=$$2} \
	   END{printf "flash %d / %d bytes, RAM %d / %d bytes (static)\n", t+d, fl, d+b, rl; \
	       if (t+d > fl || d+b > rl) {print "firmware does not fit"; exit 1}}'

$(BUILD)/test_protocol: test/test_protocol.c src/protocol.c src/protocol.h | $(BUILD)
	gcc -std=c11 -O1 -g -Wall -Wextra -Werror -fsanitize=address,undefined -o $@ test/test_protocol.c src/protocol.c

test: $(BUILD)/test_protocol
	ASAN_OPTIONS=detect_leaks=0 ./$(BUILD)/test_protocol

$(BUILD)/ws2812_sim: sim/ws2812_sim.c | $(BUILD)
	gcc -std=c11 -O2 -Wall -Wextra $(SIMAVR_CFLAGS) -o $@ $< $(SIMAVR_LIBS)

sim: $(BUILD)/ws2812_sim

check: all test sim

flash: $(BUILD)/lmuav_led.hex
	avrdude -p m328p -c arduino -P $(PORT) -b $(UPLOAD_BAUD) -U flash:w:$<:i

clean:
	rm -rf $(BUILD)
