# tpgen firmware for a Cortex-M4 board (firmware/boards/<BOARD>/).
#
#   make NAME=dc_servo MODULE_DIR=/path/to/generated GLUE_DIR=/dir/with/tpgen_glue.h \
#        BUILD_DIR=build HAL=pil BOARD=mps2-an386
#
# tpgen.firmware.build_firmware() writes tpgen_glue.h and runs this for you.
# Outputs: $(BUILD_DIR)/$(NAME)_fw.{elf,bin,hex,map}
#
# Targets: all (default), size, check-float, flash (tpgen flash: real board), clean.
# Variables: see below; everything is overridable on the command line.

FW_DIR      := $(patsubst %/,%,$(dir $(abspath $(lastword $(MAKEFILE_LIST)))))

NAME        ?=
MODULE_DIR  ?=
BUILD_DIR   ?= build
GLUE_DIR    ?= $(BUILD_DIR)
HAL         ?= pil
# The board: a folder under boards/ with board.h, link.ld and its *.c.
BOARD       ?= mps2-an386
BOARD_DIR   := $(FW_DIR)/boards/$(BOARD)
LDSCRIPT    := $(BOARD_DIR)/link.ld
# A board may share a family folder's C and headers (its board.toml's family = "<folder>",
# read here as tpgen.target.boards reads it); its own files of the same name take their
# place (tpgen.target.boards.Board.c_files): its board.h, say, includes the family's.
BOARD_FAMILY := $(shell sed -n 's/^family *= *"\([^"]*\)".*/\1/p' $(BOARD_DIR)/board.toml 2>/dev/null)
FAMILY_DIR  := $(if $(BOARD_FAMILY),$(FW_DIR)/boards/$(BOARD_FAMILY))
BOARD_SRCS  := $(sort $(notdir $(wildcard $(BOARD_DIR)/*.c $(if $(FAMILY_DIR),$(FAMILY_DIR)/*.c))))
BOARD_SRC_PATHS := $(foreach f,$(BOARD_SRCS),$(firstword $(wildcard $(BOARD_DIR)/$(f) $(FAMILY_DIR)/$(f))))
# Semihosting exit (needs a debugger or qemu); on by default for PIL only.
SEMIHOSTING ?= $(if $(filter pil,$(HAL)),1,0)
# Self-test: stop via fw_exit(0) after this many SysTick periods (empty: never).
TICK_LIMIT  ?=
# Set to 1 to let `all` succeed with floating point linked (tests only).
ALLOW_FLOAT ?= 0
# PIL UART baud rate (8N1); qemu ignores it, a real board's serial port must match.
PIL_BAUD    ?= 921600

CROSS       ?= arm-none-eabi-
CC          := $(CROSS)gcc
OBJCOPY     := $(CROSS)objcopy
SIZE        := $(CROSS)size
NM          := $(CROSS)nm

# Keep CPU_FLAGS / OPT identical to tpgen.firmware.TARGET_CPU_FLAGS / TARGET_OPT
# (tpgen passes them explicitly; tests check the defaults agree).
CPU_FLAGS   ?= -mcpu=cortex-m4 -mthumb -mfloat-abi=soft
OPT         ?= -O2
CSTD        ?= -std=c99
WARN        ?= -Wall -Wextra
EXTRA_CFLAGS ?=

HAL_SRC_pil      := hal_pil_uart.c
HAL_SRC_skeleton := hal_skeleton.c
# The drive's bench mode (bench.c): its plan's DRV_BENCH 1 (tpgen_drive.h); tpgen
# sets BENCH from the same plan, and bench.c refuses to build against DRV_BENCH 0.
BENCH       ?= 0
HAL_SRC_drive    := hal_drive.c $(if $(filter 1,$(BENCH)),bench.c)
HAL_SRC     := $(HAL_SRC_$(HAL))

CPPFLAGS    := -I$(GLUE_DIR) -I$(MODULE_DIR) -I$(BOARD_DIR) $(if $(FAMILY_DIR),-I$(FAMILY_DIR)) \
               -I$(FW_DIR) \
               -DTPGEN_SEMIHOSTING=$(SEMIHOSTING) -DPIL_BAUD=$(PIL_BAUD)u \
               $(BOARD_DEFS) \
               $(if $(TICK_LIMIT),-DTPGEN_TICK_LIMIT=$(TICK_LIMIT))
CFLAGS      := $(CPU_FLAGS) $(OPT) $(CSTD) $(WARN) -g \
               -ffunction-sections -fdata-sections $(EXTRA_CFLAGS)
LDFLAGS     := $(CPU_FLAGS) -nostdlib -L$(FW_DIR) -T $(LDSCRIPT) \
               -Wl,--gc-sections -Wl,-Map=$(BUILD_DIR)/$(NAME)_fw.map
LDLIBS      := -Wl,--start-group -lc_nano -lgcc -Wl,--end-group

OBJ_DIR     := $(BUILD_DIR)/obj
# pil_frame.c: for the PIL HAL, and for fw_exit()'s EXIT frame without semihosting.
FRAME_SRC   := $(if $(filter pil drive,$(HAL))$(filter 0,$(SEMIHOSTING)),pil_frame.c)
FW_SRCS     := startup.c fault.c main.c $(FRAME_SRC) $(HAL_SRC)
FW_OBJS     := $(addprefix $(OBJ_DIR)/,$(FW_SRCS:.c=.o)) \
               $(addprefix $(OBJ_DIR)/board_,$(BOARD_SRCS:.c=.o))
MOD_OBJ     := $(OBJ_DIR)/module_$(NAME).o
OBJS        := $(FW_OBJS) $(MOD_OBJ)

ELF         := $(BUILD_DIR)/$(NAME)_fw.elf
BIN         := $(BUILD_DIR)/$(NAME)_fw.bin
HEX         := $(BUILD_DIR)/$(NAME)_fw.hex
MAP         := $(BUILD_DIR)/$(NAME)_fw.map
FLAGS_STAMP := $(OBJ_DIR)/flags.txt

# Any symbol of the soft-float runtime or libm means floating point is linked.
FLOAT_SYMS  := __aeabi_c?[fd][a-z0-9]+|__aeabi_u?[il]2[fd]|__aeabi_[fd]2[a-z0-9]+|__[a-z]+[sd]f[0-9]|(sin|cos|tan|exp|log|pow|sqrt|floor|ceil|fabs|fmod|round)[fl]?

.PHONY: all size check-float flash clean help check-vars print-sources
all: $(ELF) $(BIN) $(HEX) check-float size

ifneq ($(filter-out clean help flash,$(or $(MAKECMDGOALS),all)),)
ifeq ($(strip $(NAME)),)
$(error NAME is not set: make NAME=<module> MODULE_DIR=<dir with NAME.c and NAME.h>)
endif
ifeq ($(strip $(MODULE_DIR)),)
$(error MODULE_DIR is not set: the directory holding $(NAME).c and $(NAME).h)
endif
ifeq ($(strip $(HAL_SRC)),)
$(error HAL=$(HAL) is unknown: use HAL=pil or HAL=skeleton)
endif
ifeq ($(wildcard $(LDSCRIPT)),)
$(error BOARD=$(BOARD) is unknown: no $(LDSCRIPT); the boards are: $(notdir $(wildcard $(FW_DIR)/boards/*)))
endif
endif

# Rebuild everything when the flags change (HAL, TICK_LIMIT, ...).
$(FLAGS_STAMP): FORCE
	@mkdir -p $(OBJ_DIR)
	@echo '$(CC) $(CPPFLAGS) $(CFLAGS) $(LDFLAGS) $(HAL) $(BENCH) $(BOARD)' | cmp -s - $@ || \
	  echo '$(CC) $(CPPFLAGS) $(CFLAGS) $(LDFLAGS) $(HAL) $(BENCH) $(BOARD)' > $@
FORCE:

$(OBJ_DIR)/%.o: $(FW_DIR)/%.c $(GLUE_DIR)/tpgen_glue.h $(FLAGS_STAMP)
	$(CC) $(CPPFLAGS) $(CFLAGS) -MMD -MP -c $< -o $@

$(MOD_OBJ): $(MODULE_DIR)/$(NAME).c $(MODULE_DIR)/$(NAME).h $(FLAGS_STAMP)
	$(CC) $(CPPFLAGS) $(CFLAGS) -MMD -MP -c $< -o $@

$(OBJ_DIR)/board_%.o: $(BOARD_DIR)/%.c $(GLUE_DIR)/tpgen_glue.h $(FLAGS_STAMP)
	$(CC) $(CPPFLAGS) $(CFLAGS) -MMD -MP -c $< -o $@

ifneq ($(FAMILY_DIR),)
$(OBJ_DIR)/board_%.o: $(FAMILY_DIR)/%.c $(GLUE_DIR)/tpgen_glue.h $(FLAGS_STAMP)
	$(CC) $(CPPFLAGS) $(CFLAGS) -MMD -MP -c $< -o $@
endif

$(ELF): $(OBJS) $(LDSCRIPT)
	$(CC) $(LDFLAGS) $(OBJS) $(LDLIBS) -o $@

$(BIN): $(ELF)
	$(OBJCOPY) -O binary $< $@

$(HEX): $(ELF)
	$(OBJCOPY) -O ihex $< $@

check-float: $(ELF)
	@if $(NM) $(ELF) | awk '{print $$NF}' | grep -Ex '$(FLOAT_SYMS)' > $(BUILD_DIR)/float_syms.txt; then \
	  echo "error: floating point linked into $(ELF):" $$(cat $(BUILD_DIR)/float_syms.txt); \
	  test "$(ALLOW_FLOAT)" = 1; \
	fi

size: $(ELF)
	@$(SIZE) -B $(ELF)

# ---- real board ------------------------------------------------------------
# Programs the build into the board with `tpgen flash` (tpgen/target/flash.py), which
# takes the probe and its commands from boards/$(BOARD)/board.toml ([probe]): OpenOCD
# over ST-LINK for the STM32F4, over the MPS2's CMSIS-DAP port for the MPS2-AN386, or
# pyOCD (FLASH_ARGS="--probe pyocd"). It needs the build record firmware.json, which
# only tpgen.target.firmware.build_firmware() (`tpgen firmware`) writes, and checks the
# image against it; so this target builds nothing. BOARD, when given, must be the
# build's (the default is the build's own board). Not run by the tests.
TPGEN       ?= tpgen
FLASH_ARGS  ?= --verify
flash:
	$(TPGEN) flash $(BUILD_DIR) $(if $(filter command line environment,$(origin BOARD)),--board $(BOARD)) $(FLASH_ARGS)

# The C sources of this build and their preprocessor flags, for the static
# analysis (tests/test_misra_firmware.py): one line each, SRCS= and CPPFLAGS=.
print-sources:
	@echo 'SRCS=$(addprefix $(FW_DIR)/,$(FW_SRCS)) $(BOARD_SRC_PATHS)'
	@echo 'CPPFLAGS=$(CPPFLAGS)'

clean:
	rm -rf $(OBJ_DIR) $(BUILD_DIR)/*_fw.elf $(BUILD_DIR)/*_fw.bin \
	       $(BUILD_DIR)/*_fw.hex $(BUILD_DIR)/*_fw.map $(BUILD_DIR)/float_syms.txt

help:
	@sed -n '1,12p' $(FW_DIR)/Makefile

-include $(OBJS:.o=.d)
