# MT-BOARD firmware: the ATmega2560 image, the host library of the tests and the simavr harness.
# Each artifact is linked to a .tmp and renamed, so a program never runs a half-written one.
#   make            build/mtboard-atmega2560.elf and .hex (avr-gcc), build/libmtboard-host.so
#   make sim        build/mtboard-sim, the simavr harness (libsimavr-dev, libelf)
#   make clean
BUILD := build
CORE := core/mtboard.c core/sensor.c
HDRS := core/mtboard.h core/config.h

AVR_CC := avr-gcc
AVR_FLAGS := -mmcu=atmega2560 -DF_CPU=16000000UL -Os -std=gnu11 -Wall -Wextra -Werror \
	-ffunction-sections -fdata-sections -Wl,--gc-sections
HOST_CC ?= cc
HOST_FLAGS := -O2 -std=c11 -Wall -Wextra -Werror -fPIC
ELF := $(BUILD)/mtboard-atmega2560.elf
# Debian's libsimavr-dev (its pkg-config file wants libelf-dev, which linking does not need)
SIMAVR_INC ?= /usr/include/simavr

.PHONY: all avr host sim clean
all: avr host

avr: $(ELF) $(BUILD)/mtboard-atmega2560.hex

$(ELF): avr/main.c $(CORE) $(HDRS) | $(BUILD)
	$(AVR_CC) $(AVR_FLAGS) -o $@.tmp avr/main.c $(CORE)
	@mv -f $@.tmp $@
	@avr-size --format=avr --mcu=atmega2560 $@ | grep -E 'Program|Data'
	@avr-size -A $@ | awk '$$1==".text"{t=$$2} $$1==".data"{d=$$2} $$1==".bss"{b=$$2} \
	  END{printf "flash %d bytes of 262144, RAM (data+bss) %d bytes of 8192\n", t+d, d+b}'

$(BUILD)/mtboard-atmega2560.hex: $(ELF)
	avr-objcopy -O ihex -R .eeprom $< $@.tmp
	@mv -f $@.tmp $@

host: $(BUILD)/libmtboard-host.so

$(BUILD)/libmtboard-host.so: host/host.c $(CORE) $(HDRS) | $(BUILD)
	$(HOST_CC) $(HOST_FLAGS) -shared -o $@.tmp host/host.c $(CORE)
	@mv -f $@.tmp $@

sim: $(BUILD)/mtboard-sim

$(BUILD)/mtboard-sim: sim/harness.c sim/harness.h sim/bridge.c ../plant_fmu/src/model.c | $(BUILD)
	$(HOST_CC) -O2 -std=gnu11 -Wall -Wextra -Werror -ffp-contract=off \
	  -I$(SIMAVR_INC) -I../plant_fmu/src -o $@.tmp \
	  sim/harness.c sim/bridge.c ../plant_fmu/src/model.c -lsimavr -lm
	@mv -f $@.tmp $@

$(BUILD):
	mkdir -p $@

clean:
	rm -rf $(BUILD)
