-- Read only: a run's index sets of the given states with their scores (ms a job
-- entered the state), as one JSON text per state. ARGV[3]: run; then state names.
-- Returns one JSON array [id, ms, id, ms, ...] per state, in order.
local out = {}
for i = 4, #ARGV do
  local rows = redis.call('ZRANGE', rkey(ARGV[3], 'st:' .. ARGV[i]), 0, -1, 'WITHSCORES')
  out[#out + 1] = #rows == 0 and '[]' or cjson.encode(rows)
end
return out
