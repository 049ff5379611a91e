# Firmware of the motor board. `make BOARD=f103rc` (the robot) or `make BOARD=qemu` (QEMU's stm32vldiscovery,
# for processor-in-the-loop runs); products in build/firmware/<board>/ at the top of the repository:
# firmware.elf, .bin, .hex, .map and size.txt. Debian: gcc-arm-none-eabi libnewlib-arm-none-eabi.
BOARD ?= qemu
TOP := $(abspath ../..)
OUT ?= $(TOP)/build/firmware/$(BOARD)
CROSS ?= arm-none-eabi-
CC := $(CROSS)gcc
OBJCOPY := $(CROSS)objcopy
SIZE := $(CROSS)size
FIRMWARE_ID ?= 0x$(shell git -C $(TOP) rev-parse --short=8 HEAD 2>/dev/null || echo 0)

ifeq ($(filter $(BOARD),f103rc qemu),)
$(error BOARD must be f103rc or qemu, not '$(BOARD)')
endif

CORE := core/app.c core/motor.c core/main.c core/startup.c core/bridge.c
PROTO := ../c/fp_protocol.c ../c/fp_mcu.c
SRCS := $(CORE) $(PROTO) boards/$(BOARD)/board.c
OBJS := $(patsubst %.c,$(OUT)/obj/%.o,$(subst ../c/,c/,$(SRCS)))

CFLAGS := -mcpu=cortex-m3 -mthumb -std=c99 -Wall -Wextra -Werror -Os -g -ffunction-sections -fdata-sections \
          -fno-common -Iboards/$(BOARD) -Icore -I../c -DFIRMWARE_ID=$(FIRMWARE_ID)u -MMD -MP $(EXTRA_CFLAGS)
LDFLAGS := -mcpu=cortex-m3 -mthumb -nostartfiles --specs=nano.specs -Wl,--gc-sections -Lcore \
           -Tboards/$(BOARD)/memory.ld -Wl,-Map=$(OUT)/firmware.map -Wl,--print-memory-usage

all: $(OUT)/firmware.elf $(OUT)/firmware.bin $(OUT)/firmware.hex $(OUT)/size.txt

$(OUT)/obj/c/%.o: ../c/%.c $(OUT)/fwid
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS) -c $< -o $@

$(OUT)/obj/%.o: %.c $(OUT)/fwid
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS) -c $< -o $@

# rebuilt only when the firmware id changes
$(OUT)/fwid: FORCE
	@mkdir -p $(OUT)
	@echo $(FIRMWARE_ID) | cmp -s - $@ || echo $(FIRMWARE_ID) > $@

$(OUT)/firmware.elf: $(OBJS) boards/$(BOARD)/memory.ld core/sections.ld
	$(CC) $(LDFLAGS) $(OBJS) -o $@ > $(OUT)/memory-usage.txt
	@cat $(OUT)/memory-usage.txt

$(OUT)/firmware.bin: $(OUT)/firmware.elf
	$(OBJCOPY) -O binary $< $@

$(OUT)/firmware.hex: $(OUT)/firmware.elf
	$(OBJCOPY) -O ihex $< $@

$(OUT)/size.txt: $(OUT)/firmware.elf
	$(SIZE) -A -d $< > $@.tmp
	$(SIZE) -B -d $< >> $@.tmp
	mv $@.tmp $@
	@tail -2 $@

clean:
	rm -rf $(OUT)

FORCE:
.PHONY: all clean FORCE

-include $(OBJS:.o=.d)
