-- A person takes a job out of the run. ARGV[3..6]: job id, reason, note, who.
-- The operator's record goes to the run's exclusions (a control key) first: the
-- export, the counts by reason and the review pages read it, not the job's hash, and a
-- password that may not write control keys (a worker's) is refused before anything
-- changed. Excluding an excluded job replaces the record and says so in the history.
-- A running attempt loses its lease at once (its next heartbeat stops it).
-- Returns {'ok', previous state} or {'missing', ''}.
local id, reason, note, who = ARGV[3], ARGV[4], ARGV[5], ARGV[6]
local k = jkey(id)
local j = redis.call('HMGET', k, 'state', 'run', 'group', 'split', 'video', 'excluded_from')
if not j[1] then return {'missing', ''} end
local before = redis.call('HGET', xkey(j[2]), id)
local from = j[1]
if from == 'excluded' then from = j[6] or 'queued' end
redis.call('HSET', xkey(j[2]), id, cjson.encode({reason = reason, note = note, by = who,
  at = NOW, split = j[4], video = j[5], from = from}))
redis.call('HSET', k, 'excluded', '1', 'exclude_reason', reason, 'exclude_note', note,
  'excluded_by', who, 'excluded_at', NOW)
if j[1] == 'excluded' then
  recount(id, j[2], j[3], 'excluded') -- another reason: the counts by reason follow
  local was = before and cjson.decode(before) or {}
  event(j[2], id, 'excluded', {'from', 'excluded', 'to', 'excluded', 'message', reason,
    'who', who, 'note', note, 'replaces', (was.reason or '?') .. ' by ' .. (was.by or '?')
    .. ((was.note and was.note ~= '') and (': ' .. was.note) or '')})
  return {'ok', 'excluded'}
end
if j[1] == 'running' then
  finish_attempt(id, {outcome = 'excluded', message = reason})
  end_ownership(id)
end
redis.call('HSET', k, 'excluded_from', j[1])
move(id, j[2], j[3], j[1], 'excluded')
event(j[2], id, 'excluded', {'from', j[1], 'to', 'excluded', 'message', reason, 'who', who,
  'note', note})
return {'ok', j[1]}
