# Crazyflie 2.x out-of-tree app: the tube MPC step onboard (README "Onboard").
#
#   make gen                                   # generate solver, step and reference into gen/
#   make CRAZYFLIE_BASE=/path/to/crazyflie-firmware          # build the firmware with the app
#   make CRAZYFLIE_BASE=/path/to/crazyflie-firmware cload    # flash it over the Crazyradio
#
# CRAZYFLIE_BASE is a checkout of bitcraze/crazyflie-firmware (with its submodules) whose
# tools/make/oot.mk provides the out-of-tree build; nothing of it lives in this repository.
REPO ?= $(abspath ../..)
PYTHON ?= $(REPO)/.venv/bin/python
REF ?= circle

ifeq ($(filter gen,$(MAKECMDGOALS)),)
ifeq ($(CRAZYFLIE_BASE),)
$(error set CRAZYFLIE_BASE to a crazyflie-firmware checkout, e.g. make CRAZYFLIE_BASE=$$HOME/crazyflie-firmware)
endif
ifeq ($(wildcard gen/flatmpc_step_data.h),)
$(error gen/ is empty: run `make gen` first)
endif
OOT_CONFIG := $(PWD)/app-config
EXTRA_CFLAGS += -I$(PWD)/gen -DFLATMPC_SINGLE -DFLATMPC_NO_TIMER
include $(CRAZYFLIE_BASE)/tools/make/oot.mk
endif

.PHONY: gen
gen:
	$(PYTHON) -m flatmpc.onboard --ref $(REF) --out gen
