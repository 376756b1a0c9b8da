#!/usr/bin/env bash
# Build the reference OpenIGTLink peers that tests/igtl/test_interop.py runs against.
#
#   .ci/openigtlink_examples.sh            # builds into build/openigtlink-examples
#   USACQ_IGTL_EXAMPLES=/tmp/igtl .ci/openigtlink_examples.sh
#
# Uses Debian's reference C++ implementation (libopenigtlink-dev, 1.11) and the
# example programs shipped as sources in openigtlink-examples:
#   Imager/ImagerServer, Imager/ImagerClient   IMAGE out of a server / a client
#   Tracker/TrackerServer, Tracker/TrackerClient  TRANSFORM out of a server / a client
#   Receiver/ReceiveServer, Receiver/ReceiveClient  print what they receive (CRC checked)
# plus usacq_sensor_probe, a small program of ours (written below) that packs and
# unpacks one SENSOR message with the reference library, since no example does.
# Installs the packages when missing (apt-get; sudo when not root).  Prints where
# the binaries are; tests find them through $USACQ_IGTL_EXAMPLES (default as above).
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
out="${USACQ_IGTL_EXAMPLES:-build/openigtlink-examples}"
case "$out" in /*) ;; *) out="$root/$out" ;; esac
packages=(libopenigtlink-dev openigtlink-examples cmake g++)
examples=/usr/share/doc/openigtlink-examples/examples

missing=()
for pkg in "${packages[@]}"; do
    if ! dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed"; then
        missing+=("$pkg")
    fi
done
if ((${#missing[@]})); then
    sudo=""
    if [ "$(id -u)" -ne 0 ]; then sudo="sudo"; fi
    echo "installing ${missing[*]}" >&2
    $sudo apt-get update
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y --no-install-recommends "${packages[@]}"
fi

# Slim Docker images exclude /usr/share/doc from dpkg: take the sources from the .deb.
if [ ! -f "$examples/Imager/ImagerServer.cxx" ]; then
    tmp="$(mktemp -d)"
    (cd "$tmp" && apt-get download openigtlink-examples >/dev/null && dpkg-deb -x ./*.deb unpacked)
    examples="$tmp/unpacked/usr/share/doc/openigtlink-examples/examples"
    if [ ! -f "$examples/Imager/ImagerServer.cxx" ]; then
        echo "error: OpenIGTLink example sources not found (looked in $examples)" >&2
        exit 1
    fi
    # shellcheck disable=SC2064
    trap "rm -rf '$tmp'" EXIT
fi

src="$out/src"
mkdir -p "$src/img" "$out/bin"
for file in Imager/ImagerServer.cxx Imager/ImagerClient.cxx Tracker/TrackerServer.cxx \
    Tracker/TrackerClient.cxx Receiver/ReceiveServer.cxx Receiver/ReceiveClient.cxx; do
    cp "$examples/$file" "$src/"
done
for raw in "$examples"/Imager/img/*.raw; do
    cp "$raw" "$src/img/"
done

cat >"$src/usacq_sensor_probe.cxx" <<'EOF'
// usacq_sensor_probe: one SENSOR message through the reference library.
//   usacq_sensor_probe write : print a SENSOR message (device "ForceSensor",
//                              values 0.5 1.0 ... 3.0, unit newton) on stdout
//   usacq_sensor_probe read  : read one SENSOR message on stdin, check its CRC,
//                              print device, unit (hex), status and values
#include <cstdio>
#include <cstring>
#include "igtlMessageHeader.h"
#include "igtlSensorMessage.h"
#include "igtl_unit.h"

static int readAll(void* buffer, size_t size)
{
  return fread(buffer, 1, size, stdin) == size;
}

int main(int argc, char* argv[])
{
  if (argc == 2 && std::strcmp(argv[1], "write") == 0)
    {
    igtl_unit_data unit;
    igtl_unit_init(&unit);
    unit.unit[0] = IGTL_UNIT_SI_DERIVED_NEWTON;
    unit.exp[0] = 1;
    igtl::SensorMessage::Pointer msg = igtl::SensorMessage::New();
    msg->SetDeviceName("ForceSensor");
    msg->SetLength(6);
    for (unsigned int i = 0; i < 6; i++)
      {
      msg->SetValue(i, 0.5 * (i + 1));
      }
    msg->SetUnit(igtl_unit_pack(&unit));
    msg->Pack();
    fwrite(msg->GetPackPointer(), 1, msg->GetPackSize(), stdout);
    return 0;
    }
  if (argc == 2 && std::strcmp(argv[1], "read") == 0)
    {
    igtl::MessageHeader::Pointer header = igtl::MessageHeader::New();
    header->InitPack();
    if (!readAll(header->GetPackPointer(), header->GetPackSize()))
      {
      std::fprintf(stderr, "short header\n");
      return 1;
      }
    header->Unpack();
    if (std::strcmp(header->GetDeviceType(), "SENSOR") != 0)
      {
      std::fprintf(stderr, "not a SENSOR message: %s\n", header->GetDeviceType());
      return 1;
      }
    igtl::SensorMessage::Pointer msg = igtl::SensorMessage::New();
    msg->SetMessageHeader(header);
    msg->AllocatePack();
    if (!readAll(msg->GetPackBodyPointer(), msg->GetPackBodySize()))
      {
      std::fprintf(stderr, "short body\n");
      return 1;
      }
    int status = msg->Unpack(1);
    if (!(status & igtl::MessageHeader::UNPACK_BODY))
      {
      std::fprintf(stderr, "CRC check failed\n");
      return 2;
      }
    std::printf("device %s\n", msg->GetDeviceName());
    std::printf("unit %016llx\n", (unsigned long long) msg->GetUnit());
    std::printf("length %u\n", msg->GetLength());
    for (unsigned int i = 0; i < msg->GetLength(); i++)
      {
      std::printf("value %.17g\n", msg->GetValue(i));
      }
    return 0;
    }
  std::fprintf(stderr, "usage: %s write|read\n", argv[0]);
  return 1;
}
EOF

cat >"$src/CMakeLists.txt" <<'EOF'
cmake_minimum_required(VERSION 3.10)
project(usacq_openigtlink_peers CXX)
find_package(OpenIGTLink REQUIRED)
include(${OpenIGTLink_USE_FILE})
foreach(program ImagerServer ImagerClient TrackerServer TrackerClient ReceiveServer
        ReceiveClient usacq_sensor_probe)
  add_executable(${program} ${program}.cxx)
  target_link_libraries(${program} OpenIGTLink)
endforeach()
EOF

cmake -S "$src" -B "$out/cmake" -DCMAKE_BUILD_TYPE=Release >"$out/cmake.log"
cmake --build "$out/cmake" -j "$(nproc)" >>"$out/cmake.log" 2>&1 || {
    cat "$out/cmake.log" >&2
    exit 1
}
for program in ImagerServer ImagerClient TrackerServer TrackerClient ReceiveServer \
    ReceiveClient usacq_sensor_probe; do
    cp "$out/cmake/$program" "$out/bin/"
done
rm -rf "$out/img"
cp -r "$src/img" "$out/img"

echo "OpenIGTLink reference peers (OpenIGTLink $(dpkg-query -W -f='${Version}' libopenigtlink-dev)):"
echo "  binaries: $out/bin"
echo "  test images: $out/img"
ls -1 "$out/bin"
