-- The owner reports a failed attempt. ARGV[3..10]: job id, token, failure class,
-- message, kind ('content' counts toward the cap, 'infra' toward the lost cap,
-- 'final' fails at once), attempt cap, lost cap, result fields (flat JSON), back-off
-- (ms) before a retry may start.
-- Returns {new state, retry_at} ('queued' with retry_at '': publish it again now;
-- 'queued' with a time: the back-off holds it, and the maintenance publishes it when
-- due; 'failed') or {'stale', state}.
local id, token, cls, msg, kind = ARGV[3], ARGV[4], ARGV[5], ARGV[6], ARGV[7]
local attempt_cap, lost_cap = tonumber(ARGV[8]), tonumber(ARGV[9])
local backoff_ms = tonumber(ARGV[11] or '0')
local k = jkey(id)
local j = redis.call('HMGET', k, 'state', 'run', 'group', 'token')
if j[1] ~= 'running' or j[4] ~= token then return {'stale', j[1] or 'missing'} end
local f = cjson.decode(ARGV[10])
set_fields(k, f)
redis.call('HSET', k, 'failure_class', cls, 'message', msg)
local to = 'queued'
if kind == 'infra' then
  local lost = redis.call('HINCRBY', k, 'infra_failures', 1)
  if lost >= lost_cap then
    to = 'failed'
    redis.call('HSET', k, 'flag', 'lost_too_often')
  end
elseif kind == 'final' then
  to = 'failed'
else
  local c = redis.call('HINCRBY', k, 'content_failures', 1)
  if c >= attempt_cap then to = 'failed' end
end
finish_attempt(id, {outcome = 'failed', failure_class = cls, message = msg,
  infrastructure = (kind == 'infra')})
end_ownership(id)
if to == 'failed' then
  redis.call('HSET', k, 'finished_at', NOW)
else
  redis.call('HSET', k, 'queued_at', NOW)
end
move(id, j[2], j[3], 'running', to)
local retry_at = ''
if to == 'queued' and backoff_ms > 0 then
  retry_at = NOW + backoff_ms
  redis.call('HSET', k, 'retry_at', retry_at)
  redis.call('ZADD', RETRIES, retry_at, id)
end
event(j[2], id, to == 'failed' and 'failed' or 'retry', {'from', 'running', 'to', to,
  'failure_class', cls, 'message', msg, 'retry_at', retry_at})
return {to, tostring(retry_at)}
