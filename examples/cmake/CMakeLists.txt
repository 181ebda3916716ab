# Builds the diffrefiner staticlib through cargo and links the C control
# loop (examples/c/control_loop.c) against it.
#
#   cmake -S examples/cmake -B build/cmake && cmake --build build/cmake
#   build/cmake/control_loop weights/diffrefiner-f32.bin weights/demo
#
# DIFFREFINER_CARGO_PROFILE: cargo profile of the staticlib (release).
# DIFFREFINER_CARGO_TARGET_DIR: cargo's target dir (default: the repo's).
cmake_minimum_required(VERSION 3.16)
project(diffrefiner_cmake_example C)

set(DIFFREFINER_ROOT "${CMAKE_CURRENT_SOURCE_DIR}/../.." CACHE PATH "diffrefiner repository root")
set(DIFFREFINER_CARGO_PROFILE "release" CACHE STRING "cargo profile of the staticlib")
set(DIFFREFINER_CARGO_TARGET_DIR "${DIFFREFINER_ROOT}/target" CACHE PATH "cargo target directory")
find_program(CARGO cargo REQUIRED)

# cargo's output directory: `dev` and `test` build into debug/.
if(DIFFREFINER_CARGO_PROFILE STREQUAL "dev" OR DIFFREFINER_CARGO_PROFILE STREQUAL "test")
  set(_profile_dir debug)
else()
  set(_profile_dir ${DIFFREFINER_CARGO_PROFILE})
endif()
set(DIFFREFINER_LIB "${DIFFREFINER_CARGO_TARGET_DIR}/${_profile_dir}/libdiffrefiner_ffi.a")

# Always ask cargo (it knows when the Rust sources changed); cheap when fresh.
add_custom_target(diffrefiner_cargo
  COMMAND "${CARGO}" build -p diffrefiner-ffi --lib --profile ${DIFFREFINER_CARGO_PROFILE}
          --target-dir "${DIFFREFINER_CARGO_TARGET_DIR}"
  WORKING_DIRECTORY "${DIFFREFINER_ROOT}"
  BYPRODUCTS "${DIFFREFINER_LIB}"
  COMMENT "cargo build -p diffrefiner-ffi (${DIFFREFINER_CARGO_PROFILE})"
  USES_TERMINAL)

add_library(diffrefiner STATIC IMPORTED GLOBAL)
set_target_properties(diffrefiner PROPERTIES
  IMPORTED_LOCATION "${DIFFREFINER_LIB}"
  INTERFACE_INCLUDE_DIRECTORIES "${DIFFREFINER_ROOT}/include")
add_dependencies(diffrefiner diffrefiner_cargo)
# What a Rust staticlib needs from the system (`--print native-static-libs`).
find_package(Threads REQUIRED)
target_link_libraries(diffrefiner INTERFACE Threads::Threads ${CMAKE_DL_LIBS} m)

add_executable(control_loop "${DIFFREFINER_ROOT}/examples/c/control_loop.c")
set_target_properties(control_loop PROPERTIES C_STANDARD 99 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
target_compile_options(control_loop PRIVATE -Wall -Wextra -Werror -pedantic)
target_link_libraries(control_loop PRIVATE diffrefiner)
