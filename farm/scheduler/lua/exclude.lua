-- A person takes a job out of the run. ARGV[3..6]: job id, reason, note, who.
-- A running attempt loses its lease at once (its next heartbeat stops it).
-- Returns {'ok', previous state} or {'missing', ''}.
local id, reason, note, who = ARGV[3], ARGV[4], ARGV[5], ARGV[6]
local k = jkey(id)
local j = redis.call('HMGET', k, 'state', 'run', 'group')
if not j[1] then return {'missing', ''} end
redis.call('HSET', k, 'excluded', '1', 'exclude_reason', reason, 'exclude_note', note,
  'excluded_by', who, 'excluded_at', NOW)
if j[1] == 'excluded' then
  recount(id, j[2], j[3], 'excluded') -- another reason: the counts by reason follow
  return {'ok', 'excluded'}
end
if j[1] == 'running' then
  finish_attempt(id, {outcome = 'excluded', message = reason})
  end_ownership(id)
end
redis.call('HSET', k, 'excluded_from', j[1])
move(id, j[2], j[3], j[1], 'excluded')
event(j[2], id, 'excluded', {'from', j[1], 'to', 'excluded', 'message', reason, 'who', who})
return {'ok', j[1]}
