# trajgen C++ example client: Debian's gRPC C++ packages, code generated from the published proto.
#   apt-get install -y cmake g++ libgrpc++-dev libprotobuf-dev protobuf-compiler \
#     protobuf-compiler-grpc
#   cmake -S clients/cpp -B build/cpp && cmake --build build/cpp -j2
cmake_minimum_required(VERSION 3.16)
project(trajgen_cpp_client LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Protobuf REQUIRED)           # CMake's FindProtobuf (Debian ships no protobuf config)
find_package(gRPC CONFIG REQUIRED)        # /usr/lib/<arch>/cmake/grpc/gRPCConfig.cmake

# The contract: protos/trajgen/v1/trajgen.proto of this repository (override with
# -DTRAJGEN_PROTO_ROOT=/path/to/protos, the folder holding trajgen/v1/trajgen.proto).
set(TRAJGEN_PROTO_ROOT "${CMAKE_CURRENT_SOURCE_DIR}/../../protos" CACHE PATH
    "folder holding trajgen/v1/trajgen.proto")
get_filename_component(TRAJGEN_PROTO_ROOT "${TRAJGEN_PROTO_ROOT}" ABSOLUTE)
set(TRAJGEN_PROTO "${TRAJGEN_PROTO_ROOT}/trajgen/v1/trajgen.proto")
if(NOT EXISTS "${TRAJGEN_PROTO}")
  message(FATAL_ERROR "trajgen.proto not found at ${TRAJGEN_PROTO} (set TRAJGEN_PROTO_ROOT)")
endif()

set(GEN_DIR "${CMAKE_CURRENT_BINARY_DIR}/gen")
set(GEN_SRCS "${GEN_DIR}/trajgen/v1/trajgen.pb.cc" "${GEN_DIR}/trajgen/v1/trajgen.grpc.pb.cc")
set(GEN_HDRS "${GEN_DIR}/trajgen/v1/trajgen.pb.h" "${GEN_DIR}/trajgen/v1/trajgen.grpc.pb.h")
file(MAKE_DIRECTORY "${GEN_DIR}")
add_custom_command(
  OUTPUT ${GEN_SRCS} ${GEN_HDRS}
  COMMAND protobuf::protoc
    "--proto_path=${TRAJGEN_PROTO_ROOT}" "--proto_path=${Protobuf_INCLUDE_DIRS}"
    "--cpp_out=${GEN_DIR}" "--grpc_out=${GEN_DIR}"
    "--plugin=protoc-gen-grpc=$<TARGET_FILE:gRPC::grpc_cpp_plugin>"
    "${TRAJGEN_PROTO}"
  DEPENDS "${TRAJGEN_PROTO}" protobuf::protoc gRPC::grpc_cpp_plugin
  COMMENT "Generating C++ code from trajgen/v1/trajgen.proto"
  VERBATIM)

add_library(trajgen_proto STATIC ${GEN_SRCS} ${GEN_HDRS})
target_include_directories(trajgen_proto PUBLIC "${GEN_DIR}")
target_link_libraries(trajgen_proto PUBLIC gRPC::grpc++ protobuf::libprotobuf)

add_executable(trajgen_client main.cpp)
target_link_libraries(trajgen_client PRIVATE trajgen_proto)
