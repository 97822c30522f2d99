-- wrk script: POST the JSON body in $BODY_FILE to the URL's path, and count non-2xx answers.
local f = assert(io.open(os.getenv("BODY_FILE"), "rb"))
wrk.method = "POST"
wrk.body = f:read("*a")
f:close()
wrk.headers["Content-Type"] = "application/json"

local bad = 0
function response(status, headers, body)
  if status ~= 200 then bad = bad + 1 end
end

function done(summary, latency, requests)
  io.write(string.format("NON2XX %d\n", summary.errors.status))
  io.write(string.format("P50_US %.1f\nP99_US %.1f\n", latency:percentile(50), latency:percentile(99)))
  io.write(string.format("REQS %d\nSECS %.3f\n", summary.requests, summary.duration / 1e6))
end
