-- A worker takes a job. ARGV[3..7]: job id, worker name, attempt token, lease (ms),
-- lost cap. Returns {'ok', attempt number} or {reason, detail}:
--   'owned'   another attempt holds a live lease (a duplicate message: drop it)
--   'state'   the job is not queued (done, failed, excluded, planned)
--   'missing' no such job
--   'not_yet' the job waits out a retry back-off until the given time (the
--             maintenance publishes it then)
--   'paused'  its run is paused by an operator (resuming publishes its queued jobs)
-- A running job whose lease has expired is taken over here (the lost attempt is
-- recorded exactly as the reaper would), so a redelivery need not wait for the reaper.
local id, worker, token = ARGV[3], ARGV[4], ARGV[5]
local lease_ms, lost_cap = tonumber(ARGV[6]), tonumber(ARGV[7])
local k = jkey(id)
local j = redis.call('HMGET', k, 'state', 'run', 'group', 'token', 'lease_deadline', 'owner', 'attempts')
local state = j[1]
if not state then return {'missing', ''} end
if state == 'running' then
  if j[4] == token then return {'ok', j[7]} end -- a retried call that already succeeded
  if tonumber(j[5] or '0') > NOW or reap_held() then return {'owned', j[6] or ''} end
  local to = lose(id, j[2], j[3], 'lost_worker',
    'lease expired (owner ' .. (j[6] or '?') .. ')', lost_cap)
  if to ~= 'queued' then return {'state', to} end
  state = 'queued'
end
if state ~= 'queued' then return {'state', state} end
-- The pause flag lives in the operator-only control hash (ledger.py: _ctl_key).
if redis.call('HGET', P .. ':ctl:run:' .. j[2], 'paused') == '1' then return {'paused', j[2]} end
local retry_at = tonumber(redis.call('HGET', k, 'retry_at') or '0')
if retry_at > NOW then return {'not_yet', tostring(retry_at)} end
redis.call('HDEL', k, 'retry_at')
redis.call('ZREM', RETRIES, id)
local n = redis.call('HINCRBY', k, 'attempts', 1)
redis.call('HSET', k, 'owner', worker, 'token', token, 'lease_deadline', NOW + lease_ms,
  'attempt_started_at', NOW, 'heartbeat_at', NOW, 'frames_done', 0)
redis.call('HSETNX', k, 'first_started_at', NOW)
redis.call('RPUSH', k .. ':attempts',
  cjson.encode({n = n, token = token, worker = worker, started_at = NOW}))
redis.call('ZADD', LEASES, NOW + lease_ms, id)
move(id, j[2], j[3], 'queued', 'running')
event(j[2], id, 'claimed', {'from', 'queued', 'to', 'running', 'worker', worker, 'attempt', n})
return {'ok', tostring(n)}
