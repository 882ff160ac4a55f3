// The C camera example's core in C++: RAII wrappers own the library's handles, errors
// become exceptions carrying the code and message. A vendor SDK's frame callback calls
// Camera::publish_copy with the buffer it was handed.
//
//   camera_cpp NAMESPACE WIDTH HEIGHT FPS FRAMES [RAW_FILE]
//
// Without RAW_FILE it renders a synthetic gradient into the loaned buffer in place.
#include <chrono>
#include <cstdio>
#include <fstream>
#include <memory>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

#include "lmoe.h"

namespace lmoe {

struct Error : std::runtime_error {
  lmoe_code code;
  Error(const char *what, lmoe_code c)
      : std::runtime_error(std::string(what) + ": " + lmoe_code_name(c) + ": " + lmoe_last_error()), code(c) {}
};

inline void check(const char *what, lmoe_code c) {
  if (c != LMOE_OK) throw Error(what, c);
}

class Camera {
 public:
  Camera(const std::string &ns, size_t max_frame_bytes) {
    lmoe_camera *raw = nullptr;
    check("lmoe_camera_open", lmoe_camera_open(ns.c_str(), max_frame_bytes, &raw));
    handle_.reset(raw);
  }

  // A loaned frame: fill pixels(), then publish(); destroyed unsent, the loan stays open
  // until the next publish, so publish it or let the camera go.
  template <class Fill>
  lmoe_published publish_in_place(uint32_t w, uint32_t h, Fill fill) {
    uint8_t *px = nullptr;
    size_t len = 0;
    check("lmoe_camera_loan", lmoe_camera_loan(handle_.get(), w, h, w * 3, LMOE_FORMAT_RGB8, &px, &len));
    fill(px, len);
    lmoe_published p{};
    check("lmoe_camera_publish", lmoe_camera_publish(handle_.get(), 0, &p));
    return p;
  }

  lmoe_published publish_copy(uint32_t w, uint32_t h, const uint8_t *src, size_t stride) {
    lmoe_published p{};
    check("lmoe_camera_publish_copy",
          lmoe_camera_publish_copy(handle_.get(), w, h, LMOE_FORMAT_RGB8, src, stride, 0, &p));
    return p;
  }

 private:
  struct Free {
    void operator()(lmoe_camera *c) const { lmoe_camera_free(c); }
  };
  std::unique_ptr<lmoe_camera, Free> handle_;
};

}  // namespace lmoe

int main(int argc, char **argv) {
  if (argc < 6) {
    std::fprintf(stderr, "usage: camera_cpp NAMESPACE WIDTH HEIGHT FPS FRAMES [RAW_FILE]\n");
    return 2;
  }
  const std::string ns = argv[1];
  const uint32_t w = std::stoul(argv[2]), h = std::stoul(argv[3]);
  const double fps = std::stod(argv[4]);
  const long frames = std::stol(argv[5]);
  std::vector<uint8_t> raw;
  if (argc > 6) {
    std::ifstream f(argv[6], std::ios::binary);
    raw.assign(std::istreambuf_iterator<char>(f), {});
    if (raw.size() < size_t(w) * h * 3) {
      std::fprintf(stderr, "camera_cpp: %s is shorter than %ux%u RGB\n", argv[6], w, h);
      return 1;
    }
  }
  try {
    std::unique_ptr<lmoe::Camera> cam;
    for (;;) {  // wait for the server
      try {
        cam = std::make_unique<lmoe::Camera>(ns, size_t(w) * h * 3);
        break;
      } catch (const lmoe::Error &e) {
        if (e.code != LMOE_ERR_NO_SERVER) throw;
        std::this_thread::sleep_for(std::chrono::milliseconds(100));
      }
    }
    const auto period = std::chrono::duration<double>(1.0 / fps);
    const auto start = std::chrono::steady_clock::now();
    lmoe_published p{};
    for (long i = 0; frames == 0 || i < frames; i++) {
      std::this_thread::sleep_until(start + std::chrono::duration_cast<std::chrono::steady_clock::duration>(period * i));
      if (!raw.empty()) {
        p = cam->publish_copy(w, h, raw.data(), size_t(w) * 3);
      } else {
        p = cam->publish_in_place(w, h, [&](uint8_t *px, size_t len) {
          for (size_t j = 0; j < len; j++) px[j] = uint8_t(j * 7 + i);
        });
      }
    }
    std::printf("frames %ld sequence %llu\n", frames, (unsigned long long)p.sequence);
  } catch (const std::exception &e) {
    std::fprintf(stderr, "camera_cpp: %s\n", e.what());
    return 1;
  }
  return 0;
}
