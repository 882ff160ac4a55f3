# Builds the C and C++ examples against liblmoe_c.
#   cargo build --release -p lmoe-client-ffi
#   make -C client/ffi/examples            # LIB_DIR defaults to target/release
# OUT is where the programs go (default: here). They link the shared library with an rpath,
# so they run without LD_LIBRARY_PATH. bad_input_static links liblmoe_c.a instead, with the
# system libraries `cargo rustc -p lmoe-client-ffi --lib --crate-type staticlib -- --print
# native-static-libs` lists (STATIC_LIBS): a binary that needs no liblmoe_c.so.
ROOT    := $(abspath $(dir $(lastword $(MAKEFILE_LIST)))/../../..)
LIB_DIR ?= $(ROOT)/target/release
OUT     ?= .
CC      ?= cc
CXX     ?= c++
CFLAGS  ?= -O2 -Wall -Wextra -Werror -std=c11
CXXFLAGS ?= -O2 -Wall -Wextra -Werror -std=c++17
INC     := -I$(ROOT)/client/ffi/include -I$(ROOT)/schema/include
LINK    := -L$(LIB_DIR) -llmoe_c -Wl,-rpath,$(abspath $(LIB_DIR))
STATIC_LIBS ?= -lgcc_s -lutil -lrt -lpthread -lm -ldl -lc
PROGS   := $(OUT)/camera $(OUT)/robot $(OUT)/bad_input $(OUT)/camera_cpp $(OUT)/bad_input_static
HEADER  := $(ROOT)/client/ffi/include/lmoe.h $(ROOT)/schema/include/lmoe_limits.h

all: $(PROGS)

$(PROGS): | $(OUT)

$(OUT):
	mkdir -p $@

$(OUT)/%: %.c $(HEADER) $(LIB_DIR)/liblmoe_c.so
	$(CC) $(CFLAGS) $(INC) -o $@ $< $(LINK) -lm

$(OUT)/bad_input_static: bad_input.c $(HEADER) $(LIB_DIR)/liblmoe_c.a
	$(CC) $(CFLAGS) $(INC) -o $@ $< $(LIB_DIR)/liblmoe_c.a $(STATIC_LIBS)

$(OUT)/camera_cpp: camera.cpp $(HEADER) $(LIB_DIR)/liblmoe_c.so
	$(CXX) $(CXXFLAGS) $(INC) -o $@ $< $(LINK)

clean:
	rm -f $(PROGS)

.PHONY: all clean
