-- The owner renews its lease and reports progress. ARGV[3..7]: job id, token,
-- lease (ms), frames done ('' to leave), frames expected ('' to leave).
-- Returns {'ok', deadline} or {'lost', state}: the caller must stop the job.
local id, token, lease_ms = ARGV[3], ARGV[4], tonumber(ARGV[5])
local k = jkey(id)
local j = redis.call('HMGET', k, 'state', 'token', 'run', 'group')
if j[1] ~= 'running' or j[2] ~= token then return {'lost', j[1] or 'missing'} end
local deadline = NOW + lease_ms
redis.call('HSET', k, 'lease_deadline', deadline, 'heartbeat_at', NOW)
if ARGV[6] ~= '' then redis.call('HSET', k, 'frames_done', ARGV[6]) end
if ARGV[7] ~= '' then redis.call('HSET', k, 'frames_expected', ARGV[7]) end
-- Progress moves the run's frame counters too (common.lua's recount).
if ARGV[6] ~= '' or ARGV[7] ~= '' then recount(id, j[3], j[4], 'running') end
redis.call('ZADD', LEASES, deadline, id)
return {'ok', tostring(deadline)}
