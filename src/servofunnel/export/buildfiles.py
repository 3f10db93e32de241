"""Build files and the example program shipped with an exported C package (templates).

Fields ``@P@`` (prefix), ``@PU@`` (upper-case prefix) and ``@NAME@`` are filled in by
:func:`servofunnel.export.generate.write_package`.
"""

from __future__ import annotations

__all__ = ["CMAKELISTS", "MAIN_C", "MAKEFILE", "STRICT_FLAGS"]

#: The warning flags the package is built with (C99, every warning an error).
STRICT_FLAGS = ("-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror")

MAKEFILE = """\
# Makefile of the servofunnel exported controller "@NAME@"
#   make            static library lib@P@.a, shared library lib@P@.so, example ./replay
#   make CC=g++ CSTD=-std=c++11 ...   the same sources as C++
CC ?= cc
CSTD ?= -std=c99
WARN ?= -Wall -Wextra -pedantic -Werror
OPT ?= -O2
CFLAGS ?= $(CSTD) $(WARN) $(OPT)
AR ?= ar
LDLIBS = -lm
SRC = @P@.c @P@_kernels.c
HDR = @P@.h @P@_kernels.h

all: lib@P@.a lib@P@.so replay

@P@.o: @P@.c $(HDR)
\t$(CC) $(CFLAGS) -fPIC -c -o $@ @P@.c
@P@_kernels.o: @P@_kernels.c @P@_kernels.h
\t$(CC) $(CFLAGS) -fPIC -c -o $@ @P@_kernels.c

lib@P@.a: @P@.o @P@_kernels.o
\t$(AR) rcs $@ @P@.o @P@_kernels.o

lib@P@.so: @P@.o @P@_kernels.o
\t$(CC) $(CFLAGS) -shared -o $@ @P@.o @P@_kernels.o $(LDLIBS)

replay: main.c @P@.h lib@P@.a
\t$(CC) $(CFLAGS) -o $@ main.c lib@P@.a $(LDLIBS)

clean:
\trm -f *.o lib@P@.a lib@P@.so replay

.PHONY: all clean
"""

CMAKELISTS = """\
# CMake build of the servofunnel exported controller "@NAME@":
#   cmake -S . -B build && cmake --build build
# gives lib@P@.a, lib@P@.so and the example ./replay.
cmake_minimum_required(VERSION 3.10)
project(@P@ C)
set(CMAKE_C_STANDARD 99)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_C_EXTENSIONS OFF)
set(SF_SOURCES @P@.c @P@_kernels.c)
add_library(@P@_static STATIC ${SF_SOURCES})
add_library(@P@_shared SHARED ${SF_SOURCES})
set_target_properties(@P@_static PROPERTIES OUTPUT_NAME @P@ POSITION_INDEPENDENT_CODE ON)
set_target_properties(@P@_shared PROPERTIES OUTPUT_NAME @P@)
add_executable(replay main.c)
target_link_libraries(replay @P@_static)
foreach(target @P@_static @P@_shared replay)
  if(NOT MSVC)
    target_compile_options(${target} PRIVATE -Wall -Wextra -pedantic -Werror)
  endif()
endforeach()
if(NOT MSVC)
  target_link_libraries(@P@_static m)
  target_link_libraries(@P@_shared m)
endif()
"""

MAIN_C = """\
/*
 * main.c -- example for the exported controller "@NAME@": replay a CSV of measurements.
 *
 *   ./replay IN.csv OUT.csv [u_max [du_max]]
 *
 * IN.csv: one row per sample, "t,y_0,...,y_{NY-1}" (a first line that does not start
 * with a number is skipped as a header). OUT.csv: "t,u..,u_ffw..,u_fb..,e..,psi,
 * y_ref..,newton_iters,status" with 17 significant digits (reads back exactly).
 * Exit status: 0, 1 on a step error (the message names the row), 2 on bad arguments.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "@P@.h"

static void vec(FILE *f, const char *name, int n)
{
    int i;
    for (i = 0; i < n; ++i) {
        if (n == 1)
            fprintf(f, ",%s", name);
        else
            fprintf(f, ",%s[%d]", name, i);
    }
}

static void vals(FILE *f, const double *x, int n)
{
    int i;
    for (i = 0; i < n; ++i) fprintf(f, ",%.17g", x[i]);
}

int main(int argc, char **argv)
{
    @P@_params par;
    @P@_ctx ctx;
    @P@_out out;
    FILE *in, *of;
    char line[8192];
    long row = 0;
    int status;
    if (argc < 3 || argc > 5) {
        fprintf(stderr, "usage: %s IN.csv OUT.csv [u_max [du_max]]\\n", argv[0]);
        return 2;
    }
    @P@_default_params(&par);
    if (argc > 3) par.u_max = strtod(argv[3], NULL);
    if (argc > 4) par.du_max = strtod(argv[4], NULL);
    status = @P@_init(&ctx, &par);
    if (status < 0) {
        fprintf(stderr, "replay: init: %s\\n", @P@_strerror(status));
        return 2;
    }
    in = fopen(argv[1], "r");
    if (!in) {
        fprintf(stderr, "replay: cannot open %s\\n", argv[1]);
        return 2;
    }
    of = fopen(argv[2], "w");
    if (!of) {
        fprintf(stderr, "replay: cannot write %s\\n", argv[2]);
        fclose(in);
        return 2;
    }
    fprintf(of, "t");
    vec(of, "u", @PU@_M);
    vec(of, "u_ffw", @PU@_M);
    vec(of, "u_fb", @PU@_M);
    vec(of, "e", @PU@_M);
    fprintf(of, ",psi");
    vec(of, "y_ref", @PU@_M);
    fprintf(of, ",newton_iters,status\\n");
    while (fgets(line, sizeof line, in)) {
        double t, y[@PU@_NY];
        char *p = line, *end;
        int i;
        ++row;
        t = strtod(p, &end);
        if (end == p) {
            if (row == 1) continue; /* header */
            fprintf(stderr, "replay: %s row %ld: no time value\\n", argv[1], row);
            return 1;
        }
        for (i = 0; i < @PU@_NY; ++i) {
            p = end;
            if (*p != ',') {
                fprintf(stderr, "replay: %s row %ld: expected %d measurement values\\n",
                        argv[1], row,
                        @PU@_NY);
                return 1;
            }
            ++p;
            y[i] = strtod(p, &end);
            if (end == p) {
                fprintf(stderr, "replay: %s row %ld: bad value %d\\n", argv[1], row, i);
                return 1;
            }
        }
        status = @P@_step(&ctx, t, y, &out);
        if (status < 0) {
            fprintf(stderr, "replay: %s row %ld (t = %.17g): %s\\n", argv[1], row, t,
                    @P@_strerror(status));
            return 1;
        }
        fprintf(of, "%.17g", t);
        vals(of, out.u, @PU@_M);
        vals(of, out.u_ffw, @PU@_M);
        vals(of, out.u_fb, @PU@_M);
        vals(of, out.e, @PU@_M);
        vals(of, &out.psi, 1);
        vals(of, out.y_ref, @PU@_M);
        fprintf(of, ",%d,%d\\n", out.newton_iters, status);
    }
    fclose(in);
    fclose(of);
    return 0;
}
"""
