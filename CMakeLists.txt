cmake_minimum_required(VERSION 3.18...4.0)

# Developer builds without pip (see README "Development"): take name/version from pyproject.toml.
if(NOT DEFINED SKBUILD_PROJECT_NAME)
  file(STRINGS "${CMAKE_CURRENT_SOURCE_DIR}/pyproject.toml" _det6d_version_line REGEX "^version = ")
  string(REGEX REPLACE "^version = \"([^\"]+)\".*" "\\1" SKBUILD_PROJECT_VERSION "${_det6d_version_line}")
  set(SKBUILD_PROJECT_NAME det6d-rt)
  set(DET6D_DEV_BUILD ON)
endif()
project(${SKBUILD_PROJECT_NAME} VERSION ${SKBUILD_PROJECT_VERSION} LANGUAGES CXX)

# Wheels must run on any x86-64 / aarch64 machine: the baseline ISA is the compiler default and hot
# loops get AVX2 / AVX-512 clones chosen at load time (DET6D_TARGET_CLONES in common.h).
# DET6D_NATIVE_ARCH=ON is for local experiments only.
option(DET6D_NATIVE_ARCH "Compile for the build machine's CPU (-march=native); never for wheels" OFF)
# ASan + UBSan build of the core and the module, for tools/sanitize.sh (never for wheels: the module
# then needs libasan preloaded into Python).
option(DET6D_SANITIZE "Build with -fsanitize=address,undefined (see tools/sanitize.sh)" OFF)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Python REQUIRED COMPONENTS Interpreter Development.Module)
if(NOT DEFINED pybind11_DIR)
  execute_process(COMMAND "${Python_EXECUTABLE}" -m pybind11 --cmakedir
                  OUTPUT_VARIABLE pybind11_DIR OUTPUT_STRIP_TRAILING_WHITESPACE ERROR_QUIET)
endif()
find_package(pybind11 CONFIG REQUIRED)
find_package(Threads REQUIRED)

# Eigen comes from the cmeel-eigen build requirement (PyPI), so no system package is needed.
# cmeel installs CMake packages under <site-packages>/cmeel.prefix; find it on the build interpreter's path.
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c
    "import sys, os; print(next((os.path.join(p, 'cmeel.prefix') for p in sys.path if os.path.isdir(os.path.join(p, 'cmeel.prefix'))), ''))"
  OUTPUT_VARIABLE DET6D_CMEEL_PREFIX OUTPUT_STRIP_TRAILING_WHITESPACE)
if(DET6D_CMEEL_PREFIX)
  list(APPEND CMAKE_PREFIX_PATH "${DET6D_CMEEL_PREFIX}")
endif()
find_package(Eigen3 3.4 CONFIG REQUIRED)

file(GLOB DET6D_CORE_SOURCES CONFIGURE_DEPENDS "${CMAKE_CURRENT_SOURCE_DIR}/cpp/src/*.cpp")
file(GLOB DET6D_BINDING_SOURCES CONFIGURE_DEPENDS "${CMAKE_CURRENT_SOURCE_DIR}/cpp/bindings/*.cpp")

# Plain C++ core (no pybind11 includes), linked into the Python module.
add_library(det6d_core STATIC ${DET6D_CORE_SOURCES})
target_include_directories(det6d_core PUBLIC "${CMAKE_CURRENT_SOURCE_DIR}/cpp/include"
                                      PRIVATE "${CMAKE_CURRENT_SOURCE_DIR}/cpp/src")
target_link_libraries(det6d_core PUBLIC Eigen3::Eigen Threads::Threads)

# -ffp-contract=off: squared distances must be (dx*dx + dy*dy) + dz*dz rounded step by step, as in the
# official kernels, so radius boundaries and FPS argmaxes land exactly where the reference puts them.
# Eigen's own vectorisation and our target clones then may use FMA only where we write fma() explicitly.
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  target_compile_options(det6d_core PUBLIC -O3 -ffp-contract=off -fno-math-errno
                                           -Wall -Wextra -Wshadow)
  if(DET6D_NATIVE_ARCH)
    target_compile_options(det6d_core PUBLIC -march=native)
  endif()
  if(DET6D_SANITIZE)
    # -O1 -g after -O3: readable reports at a speed the op tests can afford; every UB report
    # aborts (no recovery), so a finding fails the run instead of scrolling past.
    set(_det6d_san -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer)
    target_compile_options(det6d_core PUBLIC ${_det6d_san} -O1 -g)
    target_link_options(det6d_core PUBLIC ${_det6d_san})
  endif()
elseif(MSVC)
  target_compile_options(det6d_core PUBLIC /O2 /fp:precise /W3)
endif()

pybind11_add_module(_ext MODULE ${DET6D_BINDING_SOURCES})
target_include_directories(_ext PRIVATE "${CMAKE_CURRENT_SOURCE_DIR}/cpp/bindings")
target_link_libraries(_ext PRIVATE det6d_core)
target_compile_definitions(_ext PRIVATE DET6D_VERSION="${PROJECT_VERSION}")

install(TARGETS _ext LIBRARY DESTINATION det6d_rt)

if(DET6D_DEV_BUILD AND NOT DET6D_SANITIZE)
  # In-place module for PYTHONPATH=python:export development runs (the copy is git-ignored). Not for
  # the sanitizer build: tools/sanitize.sh stages its module elsewhere, so no plain Python loads it.
  add_custom_command(TARGET _ext POST_BUILD
    COMMAND ${CMAKE_COMMAND} -E copy $<TARGET_FILE:_ext> "${CMAKE_CURRENT_SOURCE_DIR}/python/det6d_rt/")
endif()
