-- A person takes an excluded job back into the run (an operator action).
-- ARGV[3..4]: job id, who. A job excluded after it finished goes back to that state
-- (its video is still on disk; a failed job stays failed until re-queued); one that
-- was planned, queued or running goes to 'queued' (the caller publishes its message).
-- The exclusion's reason and note leave the hash (the event history keeps them).
-- Returns {'ok', new state}, {'not_excluded', state} or {'missing', ''}.
local id, who = ARGV[3], ARGV[4]
local k = jkey(id)
local j = redis.call('HMGET', k, 'state', 'run', 'group', 'excluded_from', 'exclude_reason',
  'excluded_by')
if not j[1] then return {'missing', ''} end
if j[1] ~= 'excluded' then return {'not_excluded', j[1]} end
local to = j[4]
if to ~= 'succeeded' and to ~= 'failed' then to = 'queued' end
redis.call('HSET', k, 'excluded', '0', 'included_by', who, 'included_at', NOW)
redis.call('HDEL', k, 'excluded_from', 'exclude_reason', 'exclude_note', 'excluded_by',
  'excluded_at')
if to == 'queued' then redis.call('HSET', k, 'queued_at', NOW) end
move(id, j[2], j[3], 'excluded', to)
event(j[2], id, 'included', {'from', 'excluded', 'to', to, 'who', who,
  'message', 'was excluded (' .. (j[5] or '') .. ') by ' .. (j[6] or '')})
return {'ok', to}
