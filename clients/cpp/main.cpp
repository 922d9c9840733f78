// trajgen C++ example client: one Generate call for one goal, prints params, endpoint and flags.
//
//   trajgen_client [--target host:port] [--token T] [--samples N] [--deadline-ms MS] [--float32]
//                  [--goal-messages] x y theta [kappa0 [kappa_f]]
//
// Defaults: --target from TRAJGEN_GRPC_TARGET, else localhost:50051; --token from
// TRAJGEN_API_TOKEN (sent as "authorization: Bearer <token>"); --samples 100 (the server's
// default); --deadline-ms 30000. The goal goes as GenerateRequest.goals_float64_le (five
// little-endian float64, what the server reads in bulk), or with --goal-messages as a Goal
// message. Exit status: 0 served, 1 the server returned an error (its
// status code name, message and the "trajgen-field" / "retry-after-ms" trailing metadata are
// printed to stderr), 2 bad command line.
#include <grpcpp/grpcpp.h>

#include <algorithm>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <iostream>
#include <memory>
#include <string>
#include <vector>

#include "trajgen/v1/trajgen.grpc.pb.h"

namespace {

const char* CodeName(grpc::StatusCode code) {
  switch (code) {
    case grpc::StatusCode::OK: return "OK";
    case grpc::StatusCode::CANCELLED: return "CANCELLED";
    case grpc::StatusCode::UNKNOWN: return "UNKNOWN";
    case grpc::StatusCode::INVALID_ARGUMENT: return "INVALID_ARGUMENT";
    case grpc::StatusCode::DEADLINE_EXCEEDED: return "DEADLINE_EXCEEDED";
    case grpc::StatusCode::NOT_FOUND: return "NOT_FOUND";
    case grpc::StatusCode::ALREADY_EXISTS: return "ALREADY_EXISTS";
    case grpc::StatusCode::PERMISSION_DENIED: return "PERMISSION_DENIED";
    case grpc::StatusCode::RESOURCE_EXHAUSTED: return "RESOURCE_EXHAUSTED";
    case grpc::StatusCode::FAILED_PRECONDITION: return "FAILED_PRECONDITION";
    case grpc::StatusCode::ABORTED: return "ABORTED";
    case grpc::StatusCode::OUT_OF_RANGE: return "OUT_OF_RANGE";
    case grpc::StatusCode::UNIMPLEMENTED: return "UNIMPLEMENTED";
    case grpc::StatusCode::INTERNAL: return "INTERNAL";
    case grpc::StatusCode::UNAVAILABLE: return "UNAVAILABLE";
    case grpc::StatusCode::DATA_LOSS: return "DATA_LOSS";
    case grpc::StatusCode::UNAUTHENTICATED: return "UNAUTHENTICATED";
    default: return "UNKNOWN";
  }
}

std::string Env(const char* name, const std::string& fallback) {
  const char* value = std::getenv(name);
  return value && *value ? value : fallback;
}

int Usage(const char* argv0) {
  std::cerr << "usage: " << argv0
            << " [--target host:port] [--token T] [--samples N] [--deadline-ms MS] [--float32]"
               " [--goal-messages] x y theta [kappa0 [kappa_f]]\n";
  return 2;
}

bool LittleEndian() {
  const std::uint32_t one = 1;
  unsigned char first;
  std::memcpy(&first, &one, 1);
  return first == 1;
}

// Doubles as little-endian float64 bytes (goals_float64_le), byte-swapped on a big-endian host.
std::string Float64LE(const std::vector<double>& values) {
  std::string bytes(values.size() * sizeof(double), '\0');
  std::memcpy(bytes.data(), values.data(), bytes.size());
  if (!LittleEndian()) {
    for (size_t at = 0; at < bytes.size(); at += sizeof(double)) {
      std::reverse(bytes.begin() + at, bytes.begin() + at + sizeof(double));
    }
  }
  return bytes;
}

}  // namespace

int main(int argc, char** argv) {
  std::string target = Env("TRAJGEN_GRPC_TARGET", "localhost:50051");
  std::string token = Env("TRAJGEN_API_TOKEN", "");
  int samples = -1;  // absent: the server's default (100)
  long deadline_ms = 30000;
  bool float32 = false;
  bool goal_messages = false;
  std::vector<double> goal;
  try {
    for (int i = 1; i < argc; ++i) {
      std::string arg = argv[i];
      auto next = [&]() -> std::string {
        if (i + 1 >= argc) throw std::invalid_argument(arg + " needs a value");
        return argv[++i];
      };
      if (arg == "--target") target = next();
      else if (arg == "--token") token = next();
      else if (arg == "--samples") samples = std::stoi(next());
      else if (arg == "--deadline-ms") deadline_ms = std::stol(next());
      else if (arg == "--float32") float32 = true;
      else if (arg == "--goal-messages") goal_messages = true;
      else if (arg == "-h" || arg == "--help") return Usage(argv[0]) - 2;
      else goal.push_back(std::stod(arg));  // negative numbers are goal values too
    }
  } catch (const std::exception& e) {
    std::cerr << "bad argument: " << e.what() << "\n";
    return Usage(argv[0]);
  }
  if (goal.size() < 3 || goal.size() > 5) return Usage(argv[0]);
  goal.resize(5, 0.0);

  grpc::ChannelArguments args;
  args.SetMaxReceiveMessageSize(512 * 1024 * 1024);  // the server sends up to 512 MiB
  auto channel = grpc::CreateCustomChannel(target, grpc::InsecureChannelCredentials(), args);
  auto stub = trajgen::v1::TrajectoryService::NewStub(channel);

  trajgen::v1::GenerateRequest request;
  if (goal_messages) {
    trajgen::v1::Goal* g = request.add_goals();
    g->set_x(goal[0]);
    g->set_y(goal[1]);
    g->set_theta(goal[2]);
    g->set_kappa0(goal[3]);
    g->set_kappa_f(goal[4]);
  } else {
    request.set_goals_float64_le(Float64LE(goal));  // n goals: 5 n values, goal after goal
  }
  if (samples >= 0) request.set_num_samples(samples);
  request.set_request_id(1);
  if (float32) request.set_states_encoding(trajgen::v1::STATES_ENCODING_FLOAT32_LE);

  grpc::ClientContext context;
  context.set_deadline(std::chrono::system_clock::now() + std::chrono::milliseconds(deadline_ms));
  if (!token.empty()) context.AddMetadata("authorization", "Bearer " + token);

  trajgen::v1::GenerateResponse response;
  grpc::Status status = stub->Generate(&context, request, &response);
  if (!status.ok()) {
    std::cerr << "error " << CodeName(status.error_code()) << ": " << status.error_message()
              << "\n";
    for (const auto& [key, value] : context.GetServerTrailingMetadata()) {
      std::string k(key.data(), key.size());
      if (k == "trajgen-field" || k == "retry-after-ms") {
        std::cerr << k << ": " << std::string(value.data(), value.size()) << "\n";
      }
    }
    return 1;
  }

  const trajgen::v1::Trajectory& t = response.trajectories(0);
  const trajgen::v1::Params& p = t.params();
  std::printf("model %s %s\n", response.model().name().c_str(), response.model().version().c_str());
  std::printf("params kappa0=%.9g kappa1=%.9g kappa2=%.9g kappa3=%.9g arc_length_m=%.9g\n",
              p.kappa0(), p.kappa1(), p.kappa2(), p.kappa3(), p.arc_length_m());
  const trajgen::v1::EndpointError& e = t.endpoint_error();
  std::printf("endpoint_error x_m=%.9g y_m=%.9g theta_rad=%.9g\n", e.x_m(), e.y_m(),
              e.theta_rad());
  std::printf("flags in_domain=%d feasible=%d converged=%d\n", t.in_domain(), t.feasible(),
              t.converged());

  const unsigned S = response.num_samples();
  if (S > 0) {
    float end[5];  // s, x, y, theta, kappa of the last state
    if (float32) {
      // n x S x 5 little-endian float32, row-major; this request has n = 1.
      const std::string& bytes = response.states_float32_le();
      if (bytes.size() != S * 5 * sizeof(float) || !LittleEndian()) {
        std::cerr << "unexpected states_float32_le (" << bytes.size() << " bytes)\n";
        return 1;
      }
      std::memcpy(end, bytes.data() + (S - 1) * 5 * sizeof(float), sizeof end);
    } else {
      const trajgen::v1::States& st = t.states();
      end[0] = st.s_m(S - 1);
      end[1] = st.x_m(S - 1);
      end[2] = st.y_m(S - 1);
      end[3] = st.theta_rad(S - 1);
      end[4] = st.kappa_per_m(S - 1);
    }
    std::printf("states %u end s_m=%.9g x_m=%.9g y_m=%.9g theta_rad=%.9g kappa_per_m=%.9g\n", S,
                end[0], end[1], end[2], end[3], end[4]);
  }
  std::printf("timing queue_ms=%.3f compute_ms=%.3f batch_rows=%u\n", response.timing().queue_ms(),
              response.timing().compute_ms(), response.timing().batch_rows());
  return 0;
}
