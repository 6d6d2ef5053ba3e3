# USPilot latency budget, first version: what the load tester (a later issue) checks the HTTP server
# against. One entry per endpoint, each with one or more scenarios (a fixed client concurrency);
# a scenario passes when every limit it sets holds. A limit of null is not checked.
#
#   p50_ms / p95_ms       latency percentiles over the scenario's measured requests, client side, in ms
#   min_throughput_rps    completed requests per second over the measured window
#   max_error_rate        share of requests that fail (transport error, timeout, or a non-2xx status)
#
# Reference figures from the USPilot paper (GPU server, 8B model), per request:
#   - router + task decomposition: 0.6 s
#   - graph (API chain) generation: 0.13 s
#   - Redis communication per interaction: 0.47 s
#   - LLM and graph together: 0.8-1.4 s in total
# Our goals below are for the embedded SmolLM2-135M on a 2-core CPU and are mostly targets for the
# trained hidden-state router and the LLMEG planner, not for today's prompted baselines. Informal
# figures for the prompted baselines (5 sequential requests, outside a container, same 2-core
# machine, bf16, 1 torch thread, while these files were written): /route about 250 ms, /plan about
# 15 s, /answer about 1.7 s.

version: 1

target:
  description: embedded model on a 2-core CPU (deployments/server.Dockerfile defaults)
  cpu_cores: 2
  env:
    USPILOT_LLM__BACKEND: embedded
    USPILOT_LLM__DTYPE: auto
    USPILOT_LLM__TORCH_THREADS: "1"

defaults:
  base_url: http://127.0.0.1:8000
  method: POST
  warmup_requests: 5
  measured_requests: 200
  request_timeout_s: 30
  max_error_rate: 0.0

endpoints:
  route:
    path: /route
    body: {text: "Move the probe to the left carotid artery and start scanning."}
    scenarios:
      - name: single-client
        concurrency: 1
        p50_ms: 30
        p95_ms: null
        min_throughput_rps: null
        max_error_rate: 0.0
      - name: sixteen-clients
        concurrency: 16
        p50_ms: null
        p95_ms: null
        min_throughput_rps: 50
        max_error_rate: 0.0

  plan:
    path: /plan
    body: {text: "Apply gel, scan the thyroid gland and save the image."}
    measured_requests: 30
    request_timeout_s: 60
    scenarios:
      - name: single-client
        concurrency: 1
        p50_ms: 1500
        p95_ms: null
        min_throughput_rps: null
        max_error_rate: 0.0

  answer:
    path: /answer
    body: {text: "What is the normal size of an adult thyroid lobe?"}
    measured_requests: 30
    request_timeout_s: 60
    scenarios:
      - name: single-client
        concurrency: 1
        p50_ms: null
        p95_ms: 8000
        min_throughput_rps: null
        max_error_rate: 0.0
